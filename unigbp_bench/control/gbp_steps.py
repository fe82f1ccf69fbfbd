"""What the GBP controllers ask of the engine (one half step's iterations, belief means) and of a window's
formulation (how far its state moves per control step, the input of a window without input variables)."""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.control.loop import LoopSettings
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.spec import Spec
from unigbp_bench.spec.model import Planner


def iterate(engine: GBP, settings: LoopSettings) -> int:
    """Run one half step's GBP iterations; returns how many ran.

    ``settings.iters`` None: to the engine's tolerance (at most its ``max_iters``); else exactly
    ``settings.iters`` iterations (tolerance 0). No covariances or marginal beliefs are computed (the
    controllers read the means, and :meth:`GBP.covariance` where they need one).
    """
    if settings.iters is None:
        return engine.solve(covariances=False, beliefs=False).iterations
    engine.solve(max_iters=settings.iters, tol=0.0, covariances=False, beliefs=False)
    return settings.iters


def belief_means(engine: GBP, ids) -> np.ndarray:
    """The engine's current means (len(ids), d) of variables ``ids``, all of one dimension d."""
    d = int(engine.vdim[ids[0]])
    return engine.means[ids, :d]


def receding_shift(spec: Spec, window: int) -> int:
    """How many steps a receding window's state moves when the window moves one control step forward.

    1 for a window with a state variable at every step: variable (robot, kind, s) takes over what
    (robot, kind, s + 1) held. 0 for a window with gaps (``time.gaps``: variables at steps 0, 1, 2, 4,
    7, ...), which cannot be moved one step onto itself: gbpplanner's rule, where each variable keeps
    its time offset from now, so the graph, its messages, means and linearisation points stay as they
    are; only the numbers change (the current state's prior, the horizon prior's target).
    """
    steps = spec.planner.variable_steps(window)
    return 1 if np.array_equal(steps, np.arange(window + 1)) else 0


def state_only(spec: Spec) -> Spec:
    """``spec`` in the paper's formulation: the plant's own dynamics with inputs, for the state estimate
    (the message from the past clamps the applied input) of a window in another formulation."""
    return spec if spec.planner == Planner() else dataclasses.replace(spec, planner=Planner())


def planned_input(spec: Spec, x0: np.ndarray, x1: np.ndarray) -> np.ndarray:
    """The input (R, m) of a window without input variables (constant-velocity dynamics): the least-squares
    u with A_d x_0 + B_d u nearest the plan's x_1, u = pinv(B_d) (x_1 - A_d x_0) per robot (the Euler double
    integrator: the planned change of velocity, divided by dt; with the zero-order hold the input also moves
    the position, and the least squares weighs both). ``x0``, ``x1`` are (R, n)."""
    return (np.asarray(x1) - np.asarray(x0) @ spec.A_d.T) @ np.linalg.pinv(spec.B_d).T
