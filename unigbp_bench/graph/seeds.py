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
