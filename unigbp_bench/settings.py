"""Solver settings: the one home of every solver option, its default, its range and its meaning.

The spec's ``[solver]`` and ``[comms]`` tables, the CLI flags and Python keywords all produce a
:class:`GBPSettings`, :class:`GTSAMSettings` or :class:`CommsSettings` from these defaults with
``replace``; no other module writes a default of its own. Each field carries its meaning
(``metadata["help"]``, one line: the CLI's ``--help``, the starter spec's comments) and, where it has
one, its range (``metadata["range"]``, a :class:`Range`: the constructor and the spec loader both
check it, with the same rule text).
"""

from __future__ import annotations

import dataclasses
from dataclasses import dataclass, field

#: GBP message schedules (see :mod:`unigbp_bench.solvers.gbp`).
SCHEDULES = ("sweep", "robots", "cluster", "flood")
#: GTSAM methods for graphs with nonlinear factors.
METHODS = ("gauss-newton", "lm")
#: What a robot uses for an external message that did not arrive (see :class:`CommsSettings`).
STALE_POLICIES = ("reuse", "zero")


@dataclass(frozen=True)
class Range:
    """The values a numeric option may take: ``low <= v`` (``low < v`` when ``low_open``) and
    ``v <= high`` (``v < high`` when ``high_open``); None: no bound on that side.

    ``note`` follows the lower bound's rule (e.g. ``" (inf: unlimited)"``).
    """

    low: float | None = None
    high: float | None = None
    low_open: bool = False
    high_open: bool = False
    note: str = ""

    def broken(self, v) -> str | None:
        """The rule ``v`` breaks (``"must be >= 0"``, ``"must be in [0, 1)"``), or None when it is in range.

        Below the lower bound the rule names that bound alone; above the upper one, the interval.
        """
        if self.low is not None and (v <= self.low if self.low_open else v < self.low):
            return f"must be {'>' if self.low_open else '>='} {self.low:g}{self.note}"
        if self.high is not None and (v >= self.high if self.high_open else v > self.high):
            lo = "(" if self.low_open else "["
            hi = ")" if self.high_open else "]"
            return f"must be in {lo}{self.low:g}, {self.high:g}{hi}"
        return None


def option(default, meaning: str, bounds: Range | None = None, choices: tuple[str, ...] | None = None):
    """A settings field: its default, its one-line meaning and its range or choices (as field metadata)."""
    meta = {"help": meaning}
    if bounds is not None:
        meta["range"] = bounds
    if choices is not None:
        meta["choices"] = choices
    return field(default=default, metadata=meta)


def help_of(cls, name: str) -> str:
    """The one-line meaning of option ``name`` of settings class ``cls``."""
    return {f.name: f.metadata["help"] for f in dataclasses.fields(cls)}[name]


class _Settings:
    def replace(self, **changes):
        """A copy with ``changes`` applied; keys whose value is None are left as they are (no change left:
        the settings themselves, which are frozen)."""
        unknown = set(changes) - {f.name for f in dataclasses.fields(self)}
        if unknown:
            raise TypeError(f"unknown {type(self).__name__} option(s): {', '.join(sorted(unknown))}")
        changes = {k: v for k, v in changes.items() if v is not None}
        return dataclasses.replace(self, **changes) if changes else self

    def __post_init__(self):
        """Every field against its choices, its type (an integer field takes an int) and its range."""
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            choices = f.metadata.get("choices")
            if choices is not None and v not in choices:
                raise ValueError(f"{f.name} must be one of {choices}, got {v!r}")
            if f.type == "int" and (isinstance(v, bool) or not isinstance(v, int)):
                raise ValueError(f"{f.name} must be an integer, got {v!r}")
            rng = f.metadata.get("range")
            rule = None if rng is None else rng.broken(v)
            if rule is not None or (rng is not None and v != v):  # NaN is in no range
                raise ValueError(f"{f.name} {rule or 'must be a number'}, got {v!r}")


@dataclass(frozen=True)
class GBPSettings(_Settings):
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
        linearisation point to them) below ``tol`` (max abs); 0 runs ``max_iters`` iterations.
    damping : float
        Message damping beta in [0, 1) of messages that are passed iteratively (flood; the
        inter-robot messages of ``robots``); fixed points are unchanged.
    relinearise_every : int
        Nonlinear factors: move the linearisation point every this many iterations.
    relin_step : float
        Fraction of the way from the linearisation point to the belief means, in (0, 1] (``cluster``
        always takes whole steps, 1, with backtracking).
    newton : bool
        ``cluster``: after each pass, minimise the exact energy in the hinges' coordinates (their
        robots' relative positions, everything else eliminated with the pass's factor; Newton's method
        on two unknowns per hinge in contact, curvature and kinks included) wherever at most 64 hinges
        are in contact (after two such inner solves in a row that find no minimum, as stiff hinges
        cause, Gauss-Newton steps for the rest of the solve); False: the pass's Gauss-Newton step. The
        same minimum, in fewer iterations where hinges are in contact (usually one).
    line_search : bool
        Backtracking: halve the step to a new linearisation point (up to 10 times) until the
        graph's energy does not grow; if none passes, take the smallest (Gauss-Newton's rule).
    residual_tol : float
        The verdict: a converged answer must also satisfy first-order optimality, the gradient of the
        energy relative to the size of its terms (componentwise backward error) below this.
    """

    schedule: str = option("sweep", "message schedule: sweep/robots (each robot's chain exactly, then between "
                           "robots), cluster (one node per step; small teams), flood (textbook)", choices=SCHEDULES)
    max_iters: int = option(2000, "GBP iteration limit (a chain schedule's iteration is one forward-backward pass)",
                            Range(low=1))
    tol: float = option(1e-9, "stop when the belief means change by less than this (max abs)", Range(low=0.0))
    damping: float = option(0.0, "message damping in [0, 1) of the messages passed iteratively",
                            Range(low=0.0, high=1.0, high_open=True))
    relinearise_every: int = option(1, "move the linearisation point of the collision hinge every k iterations",
                                    Range(low=1))
    relin_step: float = option(0.5, "fraction of the way from the linearisation point to the belief means, (0, 1]",
                               Range(low=0.0, high=1.0, low_open=True))
    newton: bool = option(True, "cluster: after each pass, minimise the exact energy in the hinges' coordinates "
                          "(Newton's method on their relative positions); false: the Gauss-Newton step")
    line_search: bool = option(True, "accept a new linearisation point only if the energy does not grow")
    residual_tol: float = option(1e-8, "the verdict: first-order optimality (relative gradient) below this",
                                 Range(low=0.0, low_open=True))


@dataclass(frozen=True)
class GTSAMSettings(_Settings):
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

    method: str = option("gauss-newton", "nonlinear graphs: Gauss-Newton with backtracking, or GTSAM's "
                         "Levenberg-Marquardt", choices=METHODS)
    max_iters: int = option(200, "Gauss-Newton steps")
    tol: float = option(1e-9, "stop when the step is below this (max abs)")
    hard_dynamics: bool = option(False, "dynamics as exact constraints, noiseModel.Constrained")


@dataclass(frozen=True)
class CommsSettings(_Settings):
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

    radius: float = option(float("inf"), "communication radius (m), inf: unlimited",
                           Range(low=0.0, note=" (inf: unlimited)"))
    failure_rate: float = option(0.0, "gamma: the fraction of robots with every external link off each step",
                                 Range(low=0.0, high=1.0))
    drop_probability: float = option(0.0, "each external message is lost with this probability",
                                     Range(low=0.0, high=1.0, high_open=True))
    delay: int = option(0, "exchanges an external message takes to arrive (0: the same exchange)", Range(low=0))
    stale_policy: str = option("reuse", "a message that did not arrive: reuse the last one received, or zero "
                               "(no information)", choices=STALE_POLICIES)
    seed: int = option(0, "seeds the blackouts and drops", Range(low=0))
    internal_iters: int = option(1, "chain passes per outer step", Range(low=1))
    external_iters: int = option(1, "exchanges of the inter-robot messages per outer step", Range(low=1))

    @property
    def ideal(self) -> bool:
        """No fault: every robot talks to every other at once (the distributed run equals the central one)."""
        return (self.radius == float("inf") and self.failure_rate == 0.0 and self.drop_probability == 0.0
                and self.delay == 0)
