"""Each window's targets and seeds: the references or planning seeds the compiler writes into a graph,
and a receding window's previous values moved forward as the next window's start."""

from __future__ import annotations

import numpy as np

from unigbp_bench.graph.ir import Graph
from unigbp_bench.spec import Spec


def seed_trajectory(spec: Spec, robot: int, t0: float = 0.0, start=None, horizon=None) -> np.ndarray:
    """Planning-mode seed (docs/model.md#3-factors), shape (N+1, n).

    The robot's reference when it has one; otherwise the straight line from the start position
    to the goal over the window, at the constant velocity this implies, with zero velocity at N.
    """
    N = spec.horizon if horizon is None else horizon
    rob = spec.robots[robot]
    t = t0 + spec.dt * np.arange(N + 1)
    if rob.reference is not None:
        return rob.reference(t)
    p0 = (rob.start if start is None else np.asarray(start))[:2]
    frac = np.arange(N + 1)[:, None] / N
    pos = p0 + (rob.goal - p0) * frac
    vel = np.tile((rob.goal - p0) / (N * spec.dt), (N + 1, 1))
    vel[-1] = 0.0
    return np.hstack([pos, vel])


def shift_values(graph: Graph, values: np.ndarray, steps: int = 1) -> np.ndarray:
    """A receding window's previous values moved ``steps`` steps earlier, as a start for the next window.

    Variable (robot, kind, s) takes the value ``values`` held for (robot, kind, s + steps) where that
    variable exists (and has the same dimension); the others (the new last steps) take ``graph.init``,
    so call it after :func:`retarget` has written the new window's seeds. ``values`` is (total_dim,) in
    ``graph``'s layout (a :class:`Solution`'s ``values`` on the same graph); returns a new vector.
    Vectorised: no Python loop over variables.
    """
    values = np.asarray(values, dtype=np.float64)
    out = np.array(graph.init)
    if values.shape != out.shape:
        raise ValueError(f"values of shape {values.shape}, the graph has {out.shape[0]}")
    if not graph.n_variables:
        return out
    robot, step, dim = graph.arrays
    kinds, kind = np.unique(np.asarray(graph.kind, dtype=str), return_inverse=True)
    lo, hi = int(step.min()), int(step.max())
    span = hi - lo + 1

    def code(s):  # one integer per (robot, kind, step)
        return (robot * len(kinds) + kind) * span + (s - lo)

    have, target = code(step), step + int(steps)
    order = np.argsort(have)
    want = code(np.clip(target, lo, hi))
    src = order[np.clip(np.searchsorted(have[order], want), 0, len(have) - 1)]
    ok = (have[src] == want) & (target >= lo) & (target <= hi) & (dim[src] == dim)
    dst, src = np.flatnonzero(ok), src[ok]
    o, d = graph.offsets, dim[dst]
    inner = np.arange(int(d.sum())) - np.repeat(np.concatenate([[0], np.cumsum(d)[:-1]]), d)
    out[np.repeat(o[dst], d) + inner] = values[np.repeat(o[src], d) + inner]
    return out


def window_targets(spec: Spec, t0: float, starts: np.ndarray, horizon: int) -> np.ndarray:
    """Each robot's targets over one window, (R, N+1, n): its reference at t0 + k dt (tracking mode), or
    its planning seed from ``starts`` (:func:`seed_trajectory`; planning mode). They are the tracking
    factors' and the reference priors' targets and the variables' initial values."""
    if spec.mode == "planning":
        return np.array([seed_trajectory(spec, i, t0, starts[i], horizon) for i in range(spec.n_robots)])
    times = t0 + spec.dt * np.arange(horizon + 1)
    return np.array([r.reference(times) for r in spec.robots])


def goal_of(spec: Spec, robot: int) -> np.ndarray:
    """Where robot ``robot`` should end, (2,): its goal, else the end of its line reference."""
    rob = spec.robots[robot]
    return np.asarray(rob.goal if rob.goal is not None else rob.reference.end, dtype=np.float64)


def horizon_targets(spec: Spec, starts: np.ndarray, horizon: int) -> np.ndarray:
    """The horizon prior's targets h (R, n) of a window of ``horizon`` steps (docs/model.md#3-factors).

    From each start position p_0 straight towards the goal g: p_h = p_0 + min(|g - p_0|, v_max T) e, with
    T = horizon * dt and e the unit vector to the goal, and the velocity e * min(v_max, |g - p_h| / 1 s)
    (v_max = ``planner.max_speed``; the speed falls off within v_max * 1 s of the goal, as gbpplanner's).
    """
    starts = np.asarray(starts, dtype=np.float64)
    g = np.array([goal_of(spec, i) for i in range(spec.n_robots)])
    vmax, T = spec.planner.max_speed, horizon * spec.dt
    to_goal = g - starts[:, :2]
    dist = np.linalg.norm(to_goal, axis=1)
    e = to_goal / np.where(dist > 0, dist, 1.0)[:, None]
    p_h = starts[:, :2] + np.minimum(dist, vmax * T)[:, None] * e
    speed = np.minimum(vmax, np.linalg.norm(g - p_h, axis=1))
    return np.hstack([p_h, speed[:, None] * e])


def window_seeds(spec: Spec, t0: float, starts: np.ndarray, horizon: int) -> tuple[np.ndarray, np.ndarray | None]:
    """The targets and initial values of a window's state variables at their steps
    (``spec.planner.variable_steps``), (R, M+1, n), and the horizon targets (R, n) (None without a horizon
    prior). With the horizon prior the states start on the straight line from the start to h, at the
    fraction s / N of the way (gbpplanner's initialisation); otherwise at :func:`window_targets`."""
    steps = spec.planner.variable_steps(horizon)
    if not spec.planner.horizon_prior:
        return window_targets(spec, t0, starts, horizon)[:, steps], None
    starts = np.asarray(starts, dtype=np.float64)
    h = horizon_targets(spec, starts, horizon)
    frac = (steps / horizon)[None, :, None]
    return starts[:, None] + (h - starts)[:, None] * frac, h

