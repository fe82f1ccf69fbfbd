"""Solver settings: the one home of every solver option and its default.

The spec's ``[solver]`` table, the CLI flags and Python keywords all produce a :class:`GBPSettings`
(or :class:`GTSAMSettings`) from these defaults with :meth:`GBPSettings.replace`; no other module
writes a default of its own.
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass

#: GBP message schedules (see :mod:`unigbp_bench.solvers.gbp`).
SCHEDULES = ("sweep", "robots", "cluster", "flood")
#: GTSAM methods for graphs with nonlinear factors.
METHODS = ("gauss-newton", "lm")


class _Replace:
    def replace(self, **changes):
        """A copy with ``changes`` applied; keys whose value is None are left as they are."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(f"unknown {type(self).__name__} option(s): {', '.join(sorted(unknown))}")
        return dataclasses.replace(self, **{k: v for k, v in changes.items() if v is not None})


@dataclass(frozen=True)
class GBPSettings(_Replace):
    """Options of the GBP engine.

    Attributes
    ----------
    schedule : {"sweep", "robots", "cluster", "flood"}
        ``sweep`` and ``robots`` (the same schedule): each robot's chain exactly by one
        forward-backward pass, then the messages of factors between robots. ``cluster``: the robots'
        states of one step as one chain node, exact on the time chain (costs (R n)^3 per step: small
        teams). ``flood``: every message at once from the previous beliefs (the textbook schedule).
    max_iters : int
        Iterations (a chain schedule's iteration is one forward-backward pass).
    tol : float
        Convergence: the change of the belief means (and, with nonlinear factors, the distance of the
        linearisation point to them) below ``tol`` (max abs).
    damping : float
        Message damping beta in [0, 1) of messages that are passed iteratively (flood; the
        inter-robot messages of ``robots``); fixed points are unchanged.
    relinearise_every : int
        Nonlinear factors: move the linearisation point every this many iterations.
    relin_step : float
        Fraction of the way from the linearisation point to the belief means, in (0, 1] (``cluster``
        always takes Gauss-Newton steps, 1, with backtracking).
    line_search : bool
        Backtracking: halve the step to a new linearisation point (up to 10 times) until the
        graph's energy does not grow; if none passes, take the smallest (Gauss-Newton's rule).
    residual_tol : float
        The verdict: a converged answer must also satisfy first-order optimality, the gradient of the
        energy relative to the size of its terms (componentwise backward error) below this.
    """

    schedule: str = "sweep"
    max_iters: int = 2000
    tol: float = 1e-9
    damping: float = 0.0
    relinearise_every: int = 1
    relin_step: float = 0.5
    line_search: bool = True
    residual_tol: float = 1e-8

    def __post_init__(self):
        if self.schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {self.schedule!r}")
        if not (isinstance(self.max_iters, int) and self.max_iters >= 1):
            raise ValueError(f"max_iters must be an integer >= 1, got {self.max_iters!r}")
        if not 0.0 <= self.damping < 1.0:
            raise ValueError(f"damping must be in [0, 1), got {self.damping}")
        if not 0.0 < self.relin_step <= 1.0:
            raise ValueError(f"relin_step must be in (0, 1], got {self.relin_step}")
        if not (isinstance(self.relinearise_every, int) and self.relinearise_every >= 1):
            raise ValueError(f"relinearise_every must be an integer >= 1, got {self.relinearise_every!r}")
        if not (self.tol >= 0.0 and self.residual_tol > 0.0):
            raise ValueError(f"tol must be >= 0 and residual_tol > 0, got {self.tol}, {self.residual_tol}")


@dataclass(frozen=True)
class GTSAMSettings(_Replace):
    """Options of the GTSAM backend.

    Attributes
    ----------
    method : {"gauss-newton", "lm"}
        Graphs with nonlinear factors: our Gauss-Newton loop with backtracking, or GTSAM's
        Levenberg-Marquardt.
    max_iters : int
        Nonlinear iterations.
    tol : float
        Stop when the step is below ``tol`` (max abs).
    hard_dynamics : bool
        Dynamics as exact constraints (``noiseModel.Constrained``).
    """

    method: str = "gauss-newton"
    max_iters: int = 200
    tol: float = 1e-9
    hard_dynamics: bool = False

    def __post_init__(self):
        if self.method not in METHODS:
            raise ValueError(f"method must be one of {METHODS}, got {self.method!r}")


#: What a robot uses for an external message that did not arrive (see :class:`CommsSettings`).
STALE_POLICIES = ("reuse", "zero")


@dataclass(frozen=True)
class CommsSettings(_Replace):
    """The communication model of distributed GBP (:mod:`unigbp_bench.solvers.distributed`).

    Attributes
    ----------
    radius : float
        Communication radius (m), ``inf`` for unlimited. Two robots are neighbours when their current
        positions are at most ``radius`` apart (k-d tree, recomputed each control step); a factor
        between robots that are not neighbours does not exist in that step.
    failure_rate : float
        gamma in [0, 1]: each control step round(gamma * robots) robots, drawn at random, have every
        external link off (gbpplanner's failure model); nothing is sent or received on them.
    drop_probability : float
        In [0, 1): each external message is lost independently with this probability.
    delay : int
        Exchanges (outer steps) an external message takes to arrive, >= 0 (0: the same exchange).
    stale_policy : {"reuse", "zero"}
        What a robot uses when a message does not arrive: the last one received, or none (zero
        information) for that exchange.
    seed : int
        Seeds the blackouts and drops (the same seed gives the same messages).
    internal_iters : int
        Chain passes per outer step (each exact; more than one repeats the same answer).
    external_iters : int
        Exchanges of the inter-robot messages per outer step.
    """

    radius: float = float("inf")
    failure_rate: float = 0.0
    drop_probability: float = 0.0
    delay: int = 0
    stale_policy: str = "reuse"
    seed: int = 0
    internal_iters: int = 1
    external_iters: int = 1

    def __post_init__(self):
        if not (self.radius >= 0.0):
            raise ValueError(f"radius must be >= 0 (inf: unlimited), got {self.radius}")
        if not 0.0 <= self.failure_rate <= 1.0:
            raise ValueError(f"failure_rate must be in [0, 1], got {self.failure_rate}")
        if not 0.0 <= self.drop_probability < 1.0:
            raise ValueError(f"drop_probability must be in [0, 1), got {self.drop_probability}")
        for name in ("delay", "seed", "internal_iters", "external_iters"):
            v, low = getattr(self, name), 0 if name in ("delay", "seed") else 1
            if isinstance(v, bool) or not isinstance(v, int) or v < low:
                raise ValueError(f"{name} must be an integer >= {low}, got {v!r}")
        if self.stale_policy not in STALE_POLICIES:
            raise ValueError(f"stale_policy must be one of {STALE_POLICIES}, got {self.stale_policy!r}")

    @property
    def ideal(self) -> bool:
        """No fault: every robot talks to every other at once (the distributed run equals the central one)."""
        return (self.radius == float("inf") and self.failure_rate == 0.0 and self.drop_probability == 0.0
                and self.delay == 0)
