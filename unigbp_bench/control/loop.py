"""The closed loop (docs/model.md#6-the-closed-loop): one simulation loop that every controller runs in.

:func:`simulate` owns the plant, the noise, the timing and the recording. Each control step k = 0..K-1:
the plant is measured (z_k, used where ``measured(spec, k)``), the controller absorbs it and returns
u_k (:meth:`Controller.act`), the plant applies u_k. At k = K the controller absorbs the last
measurement and gives its last estimate (:meth:`Controller.finish`). The controller's set-up
(:meth:`Controller.reset`) is outside the timed loop; whatever it defers to its first step is inside.
"""

from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Protocol

import numpy as np

from unigbp_bench.control.plant import Plant, draw_noise, measured, n_steps
from unigbp_bench.control.references import references, run_references
from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.spec import Spec

POLICIES = ("receding", "full")
CARRIES = ("past", "belief")  # LoopSettings.carry: the message from the past, or the ablation


@dataclass(frozen=True)
class LoopSettings:
    """How the closed loop runs.

    Attributes
    ----------
    policy : {"receding", "full"}
        ``receding``: a window of ``window`` steps from the current time (the LQR stacks: the tracking
        LQR's horizon); ``full``: one window over the whole run (the LQR: the horizon to the run's end).
    window : int
        Receding-horizon window N (steps).
    iters : int or None
        GBP iterations per half step; None: iterate to ``tol`` (at most ``max_iters``).
    schedule, tol, max_iters : optional
        Override the spec's ``[solver]`` settings (None: the spec's; see :meth:`gbp_settings`).
    comms : CommsSettings or None
        Run the GBP controller distributed (:class:`~unigbp_bench.solvers.distributed.DistributedGBP`)
        over this network; receding policy only. Each control step the neighbours are found from the
        robots' true positions (k-d tree, ``comms.radius``) and the window has collision factors between
        neighbours only: they appear and disappear as robots come in and out of range. With the same
        neighbours as the step before the window shifts in place, else it is a new engine warm-started
        from the last; the blackouts are drawn for each step, and a message still in flight
        (``comms.delay``) when the window moves is lost. None: centralised.
    carry : {"past", "belief"}
        What the receding policy carries into the next window's start prior: ``"past"`` (default)
        the message from the past (:class:`~unigbp_bench.control.estimators.PastMessage`, the filtered
        estimate predicted one step); ``"belief"`` the window's belief of x_1, an ablation that double
        counts the window's control costs in the state estimate
        (:class:`~unigbp_bench.control.gbp_receding.RecedingGBP`).
    """

    policy: str = "receding"
    window: int = 50
    iters: int | None = None
    schedule: str | None = None
    tol: float | None = None
    max_iters: int | None = None
    comms: CommsSettings | None = None
    carry: str = "past"

    def __post_init__(self):
        if self.policy not in POLICIES:
            raise ValueError(f"policy must be one of {POLICIES}, got {self.policy!r}")
        if self.carry not in CARRIES:
            raise ValueError(f"carry must be one of {CARRIES}, got {self.carry!r}")

    def gbp_settings(self, spec: Spec) -> GBPSettings:
        """The GBP controller's settings: the spec's ``[solver]`` table with this loop's overrides."""
        return spec.solver.replace(schedule=self.schedule, tol=self.tol, max_iters=self.max_iters)


@dataclass
class Run:
    """One controller's closed-loop run: true states, inputs, estimates, wall time per step.

    Attributes
    ----------
    controller : str
        The controller's registered name.
    x_true : ndarray (R, K+1, n)
        The plant's states.
    u : ndarray (R, K, m)
        The applied inputs.
    x_est : ndarray (R, K+1, n)
        The state each input was computed from (the controller's estimate of x_k).
    seconds_per_step : float
        Wall time of the loop (s) over K.
    gbp_iterations : int
        Solver iterations over the run (GBP's, or the modular planner's Gauss-Newton iterations).
    ref : ndarray (R, K+1, n) or None
        The reference it followed (None: read from a cache that does not hold it).
    plan : ndarray (R, K+1, n) or None
        The state the controller meant to reach at step k, planned one step earlier (its window's x_1;
        the reference for the LQR stacks, which plan nothing); ``plan[:, 0]`` is the start.
    comms : dict or None
        Distributed GBP: per control step and robot, arrays (K+1, R)
        (:class:`~unigbp_bench.control.gbp_distributed.DistributedRecedingGBP`).
    z : ndarray (R, K+1, m_y) or None
        Every step's measurement (used where ``measured(spec, k)``).
    x_filt : ndarray (R, K+1, n) or None
        Receding GBP: x_k's belief from the past (the Kalman filter's x_k|k).
    """

    controller: str
    x_true: np.ndarray
    u: np.ndarray
    x_est: np.ndarray
    seconds_per_step: float
    gbp_iterations: int = 0
    ref: np.ndarray | None = None
    plan: np.ndarray | None = None
    comms: dict | None = None
    z: np.ndarray | None = None
    x_filt: np.ndarray | None = None


@dataclass(frozen=True)
class Observation:
    """What a controller is given at control step k.

    Attributes
    ----------
    k : int
        The control step (0..K).
    z : ndarray (R, m_y)
        The measurement of step k; read only when ``has_z``.
    has_z : bool
        Whether step k has a measurement (:func:`~unigbp_bench.control.plant.measured`).
    positions : ndarray (R, 2)
        The robots' true positions (m): for the radio range of a distributed controller (who can hear
        whom), never for an estimate.
    """

    k: int
    z: np.ndarray
    has_z: bool
    positions: np.ndarray


class Controller(Protocol):
    """A closed-loop controller, as :func:`simulate` drives it.

    Attributes
    ----------
    name : str
        Its registered name (``Run.controller``).
    iterations : int
        Solver iterations so far (0 for a controller that solves nothing iteratively).
    estimate : ndarray (R, n)
        After :meth:`act` / :meth:`finish` at step k: its estimate of x_k (``Run.x_est``).
    planned : ndarray (R, n)
        After :meth:`act` at step k: the state it plans for step k+1 (``Run.plan``).
    """

    name: str
    iterations: int
    estimate: np.ndarray
    planned: np.ndarray

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        """Set up for a run of ``spec`` (goal-only robots already given their run-long line)."""

    def act(self, obs: Observation) -> np.ndarray:
        """Absorb step k's measurement and return the input u_k (R, m)."""

    def finish(self, obs: Observation) -> None:
        """Absorb the last step's (k = K) measurement; sets the last estimate."""

    def record(self) -> dict:
        """The Run fields it recorded beyond the loop's: any of ``ref``, ``plan``, ``comms``, ``x_filt``."""


def simulate(spec: Spec, controller: Controller, settings: LoopSettings, seed: int, progress=None) -> Run:
    """One controller in closed loop with the true plant, one seed.

    Parameters
    ----------
    spec : Spec
        The problem; goal-only robots follow the run-long line (:func:`run_references`).
    controller : Controller
        A fresh controller (:func:`~unigbp_bench.control.registry.make_controller`).
    settings : LoopSettings
        Passed to ``controller.reset``.
    seed : int
        The noise seed (:func:`draw_noise`): the same for every controller.
    progress : optional
        Anything with ``update(1)``, called after each applied input (a tqdm bar).

    Returns
    -------
    Run
        K = :func:`n_steps` control steps; ``ref`` the :func:`references` unless the controller recorded
        its own, ``plan[:, 0]`` the start unless the controller recorded its own plan.
    """
    spec = run_references(spec)
    K, R, n, m = n_steps(spec), spec.n_robots, spec.n, spec.m
    plant = Plant(spec, *draw_noise(spec, K, seed))
    controller.reset(spec, settings)
    x_true, u_all, x_est = np.zeros((R, K + 1, n)), np.zeros((R, K, m)), np.zeros((R, K + 1, n))
    z_all = np.zeros((R, K + 1, spec.m_y))
    x_true[:, 0] = plant.x
    plan = x_true.copy()
    t0 = time.perf_counter()
    for k in range(K + 1):
        z = z_all[:, k] = plant.measure()
        obs = Observation(k, z, measured(spec, k), plant.x[:, :2])
        if k == K:
            controller.finish(obs)
            x_est[:, k] = controller.estimate
            break
        u = controller.act(obs)
        x_est[:, k], plan[:, k + 1] = controller.estimate, controller.planned
        plant.step(u)
        u_all[:, k], x_true[:, k + 1] = u, plant.x
        if progress is not None:
            progress.update(1)
    secs = (time.perf_counter() - t0) / K
    extra = {"ref": None, "plan": plan, "comms": None, "x_filt": None, **controller.record()}
    if extra["ref"] is None:
        extra["ref"] = references(spec, K)
    return Run(controller.name, x_true, u_all, x_est, secs, controller.iterations, z=z_all, **extra)
