"""The spec compiler: a :class:`~unigbp_bench.spec.Spec` and one window's arguments -> the graph IR
(docs/model.md#2-variables-of-one-window and #3-factors), and a compiled window moved forward in place."""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph.ir import Graph, Layout, Window, copy_array, copy_measurements
from unigbp_bench.graph.seeds import window_seeds
from unigbp_bench.spec import Spec


def start_precision(spec: Spec, start_cov) -> np.ndarray:
    """The start priors' precision: sigma_start^-2 I, or each robot's ``start_cov`` (R, n, n) inverted."""
    eye = np.eye(spec.n)
    if start_cov is None:
        return spec.weights.sigma_start ** -2 * eye
    W = np.linalg.solve(np.asarray(start_cov, dtype=np.float64), np.broadcast_to(eye, (spec.n_robots, *eye.shape)))
    return 0.5 * (W + np.swapaxes(W, 1, 2))


def sensor_precision(spec: Spec) -> np.ndarray:
    """The sensor prior's precision, the measurement covariance inverted (m_y, m_y), symmetric."""
    W = np.linalg.solve(spec.noise.measurement_covariance(), np.eye(spec.m_y))
    return 0.5 * (W + W.T)


def retarget(graph: Graph, spec: Spec, *, t0: float, starts, start_cov=None, measurements=None,
             known_inputs=None) -> Graph:
    """Rewrite a compiled window's numbers in place: the window of the same spec and horizon starting at
    ``t0``, from ``starts`` (with ``start_cov``), with ``measurements`` and ``known_inputs``, on the same
    variables and factors (a receding window moved forward; :meth:`GBP.advance` then re-reads it).
    ``spec`` is the spec ``graph`` was compiled from.

    The start priors, the tracking factors' or reference priors' targets (:func:`window_targets`), the
    sensor priors, the clamped inputs' targets and the initial values are rewritten. ``measurements``
    must mark only steps that have a sensor node; a sensor node left unmarked gets a zero-precision
    prior (it says nothing), and the graph then has a node that :func:`compile_spec` would not build, so
    its ``layout.window`` is cleared for good (an independent compiler cannot rebuild it; GBP solves it
    as it is). Otherwise ``layout.window`` and ``layout.t0`` follow the new window.

    Raises
    ------
    ValueError
        For a graph that :func:`compile_spec` did not build, or a measurement without a sensor node.
    """
    lay = graph.layout
    if lay is None or "x" not in lay.steps or lay.robots != spec.n_robots or lay.mode != spec.mode:
        raise ValueError("retarget needs a window compiled by compile_spec from this spec")
    N, R, n = lay.horizon, spec.n_robots, spec.n
    starts = np.array(starts, dtype=np.float64)
    refs, h = window_seeds(spec, t0, starts, N)
    plan = _retarget_plan(graph, spec)
    by = plan["batches"]
    by["start"].W = np.broadcast_to(start_precision(spec, start_cov), by["start"].W.shape)
    by["start"].params["b"] = starts
    if "horizon_prior" in by:
        by["horizon_prior"].params["b"] = h
    for name in ("tracking", "reference_prior"):
        if name in by:
            by[name].params["b"] = refs.reshape(-1, n)
    if "dynamics_known_input" in by:
        known = np.asarray(known_inputs, dtype=np.float64).reshape(R, N, spec.m)
        by["dynamics_known_input"].params["b"] = (known @ spec.B_d.T).reshape(-1, n)
    init = np.array(graph.init)
    for cols in plan["seeded"]:
        init[cols] = refs.reshape(-1)
    silenced = False
    if "sensor_prior" in by:
        b = by["sensor_prior"]
        ry, sy = plan["sensed"]
        z = np.asarray(measurements["z"], dtype=np.float64) if measurements is not None else None
        mask = np.zeros((R, N + 1), bool) if measurements is None else np.asarray(measurements["mask"], bool)
        if np.any(mask & plan["unsensed"]):
            raise ValueError("retarget: a measurement at a step without a sensor node; compile the window again")
        on = mask[ry, sy]
        silenced = not bool(np.all(on))
        b.W = np.where(on[:, None, None], sensor_precision(spec), 0.0)
        if z is not None:
            b.params["b"] = np.where(on[:, None], z[ry, sy], 0.0)
            init[plan["y_cols"]] = b.params["b"].reshape(-1)
    elif measurements is not None and np.any(measurements["mask"]):
        raise ValueError("retarget: a measurement at a step without a sensor node; compile the window again")
    graph.set_init(init)
    window = None if (silenced or lay.window is None) else dataclasses.replace(
        lay.window, t0=float(t0), starts=starts.copy(), start_cov=copy_array(start_cov),
        measurements=copy_measurements(measurements), known_inputs=copy_array(known_inputs))
    known = lay.known_inputs if known_inputs is None else copy_array(known_inputs)
    graph.layout = dataclasses.replace(lay, t0=float(t0), window=window, known_inputs=known)
    return graph


def _retarget_plan(graph: Graph, spec: Spec) -> dict:
    """What :func:`retarget` indexes by, which depends only on the window's variables and factors: the
    batches by name, the columns of the seeded x and r values in the stacked vector, the (robot, step)
    of each sensor node, the steps a measurement may not mark, and the sensor values' columns. Computed
    once per layout of steps and list of batches (a receding window keeps both)."""
    lay = graph.layout
    key = (lay.steps, [id(b) for b in graph.batches])
    if graph._retarget is not None and graph._retarget[0][0] is key[0] and graph._retarget[0][1] == key[1]:
        return graph._retarget[1]
    N, n = lay.horizon, spec.n
    robot, step = graph.arrays[:2]
    o = graph.offsets
    plan = {"batches": {b.name: b for b in graph.batches},
            "seeded": [(o[graph.ids(k)][..., None] + np.arange(n)).reshape(-1) for k in ("x", "r") if k in lay.steps]}
    if "sensor_prior" in plan["batches"]:
        yv = plan["batches"]["sensor_prior"].var_ids[:, 0]
        has_node = np.zeros((spec.n_robots, N + 1), bool)
        has_node[robot[yv], step[yv]] = True
        unsensed = ~has_node
        unsensed[:, _columns(lay.steps["x"], N) < 0] = True  # no state variable there either
        plan.update(sensed=(robot[yv], step[yv]), unsensed=unsensed,
                    y_cols=(o[yv][:, None] + np.arange(spec.m_y)).reshape(-1))
    graph._retarget = (key, plan)
    return plan


def _columns(steps, horizon: int) -> np.ndarray:
    """(horizon+1,) int: the column of each step among the state variables' ``steps``, -1 for a step without one."""
    col = np.full(horizon + 1, -1, dtype=np.int64)
    col[np.asarray(steps, dtype=np.int64)] = np.arange(len(steps))
    return col


def compile_spec(spec: Spec, *, t0: float = 0.0, starts=None, horizon: int | None = None,
                 measurements=None, known_inputs=None, collisions: bool | None = None,
                 objective: bool = True, start_cov=None, collision_pairs=None) -> Graph:
    """Compile a spec into the graph IR of one planning window (docs/model.md#2-variables-of-one-window and #3-factors).

    Parameters
    ----------
    spec : Spec
    t0 : float
        Window start time (s); references are evaluated at t0 + k dt.
    starts : array (robots, n), optional
        Start states (default: the spec's ``start``).
    horizon : int, optional
        N (default: the spec's ``time.horizon``).
    measurements : dict, optional
        ``{"z": (robots, N+1, m_y), "mask": (robots, N+1) bool}``: a sensor node y_k (m_y,) with its
        prior and measurement factor y_k - C x_k (C = ``spec.sensor``) for every step where the mask is set.
    known_inputs : array (robots, N, m), optional
        Clamp the inputs: no u variables; dynamics use ``dynamics_known_input`` with b = B_d u_k.
    collisions : bool, optional
        Add collision factors (default: the spec's ``collisions``).
    collision_pairs : array of int (P, 3), optional
        Only these collision factors, as rows (i, j, k) with i < j, k >= 1 (e.g. from
        :func:`near_pairs`); default: every pair at every step k = 1..N.
    start_cov : array (robots, n, n), optional
        Covariance of each start prior (default sigma_start^2 I); the closed loop passes the previous
        window's belief here.
    objective : bool
        Add the control objective (effort, tracking, reference priors). ``False`` leaves the pure
        estimation graph: start prior, dynamics and measurements (docs/model.md#t1).

    Returns
    -------
    Graph
        Variables x (n,) at k = 0..N, u (m,) at k = 0..N-1 (unless ``known_inputs``), r (n,) at
        k = 0..N (planning mode), y (n,) where measured, for every robot; in a window with gaps
        (``spec.planner.variable_steps``) the x (and r) variables only at those steps, and measurements
        and collision pairs only there (a collision pair at a step without a state variable is left out);
        with constant-velocity dynamics no u; with the horizon prior no r and no tracking; factor batches as listed in
        docs/model.md, section 3. ``graph.layout`` keeps N, t0, the steps of each kind and the
        arguments of this call (``layout.window``, a :class:`Window`), never the spec itself.

    Examples
    --------
    >>> import unigbp_bench as ub
    >>> graph = ub.compile_spec(ub.load_spec("exp1"), horizon=10)
    >>> graph.n_variables, [b.name for b in graph.batches]
    (42, ['start', 'dynamics', 'effort', 'tracking'])
    """
    N = spec.horizon if horizon is None else int(horizon)
    n, m, R = spec.n, spec.m, spec.n_robots
    w, plan = spec.weights, spec.planner
    cv = plan.dynamics == "constant_velocity"
    if cv and known_inputs is not None:
        raise ValueError("constant-velocity dynamics have no inputs to clamp (known_inputs)")
    A_d, B_d = spec.A_d, spec.B_d
    planning = spec.mode == "planning"
    collide = spec.collisions if collisions is None else collisions
    starts = np.array([r.start for r in spec.robots]) if starts is None else np.array(starts, float)  # a copy
    window = Window(t0=float(t0), starts=copy_array(starts), horizon=horizon if horizon is None else int(horizon),
                    measurements=copy_measurements(measurements), known_inputs=copy_array(known_inputs),
                    collisions=collisions, objective=bool(objective),
                    start_cov=copy_array(start_cov),
                    collision_pairs=None if collision_pairs is None else np.array(collision_pairs, dtype=np.int64))
    g = Graph()
    ks = plan.variable_steps(N)
    col = _columns(ks, N)
    with_u = known_inputs is None and not cv
    with_r = planning and objective and not plan.horizon_prior
    steps = {"x": list(ks)}
    if with_u:
        steps["u"] = list(ks[:-1])
    if with_r:
        steps["r"] = list(ks)
    g.layout = Layout(robots=R, steps={k: tuple(int(s) for s in v) for k, v in steps.items()}, horizon=N,
                      t0=t0, mode=spec.mode, known_inputs=known_inputs, window=window)

    refs, h = window_seeds(spec, t0, starts, N)  # (R, M+1, n) at the steps ks; (R, n) or None
    for i in range(R):
        for c, k in enumerate(ks):
            g.add_variable(i, "x", int(k), n, init=refs[i, c])
        if with_u:
            for k in ks[:-1]:
                g.add_variable(i, "u", int(k), m)
        if with_r:
            for c, k in enumerate(ks):
                g.add_variable(i, "r", int(k), n, init=refs[i, c])
    X = np.array([[g.id(i, "x", int(k)) for k in ks] for i in range(R)])  # (R, N+1)

    eye = np.eye(n)
    g.add_batch(fac.start(n), X[:, 0], start_precision(spec, start_cov), b=starts)

    W_dyn = w.sigma_dynamics ** -2 * eye
    if cv:
        dts = np.tile(np.diff(ks) * spec.dt, R)
        ids = np.stack([X[:, :-1], X[:, 1:]], axis=-1).reshape(-1, 2)
        g.add_batch(fac.ConstantVelocity(n // 2), ids, fac.cv_precision(dts, plan.sigma_acceleration, n // 2),
                    dt=dts, b=np.zeros((len(ids), n)))
    elif known_inputs is None:
        U = np.array([[g.id(i, "u", int(k)) for k in ks[:-1]] for i in range(R)])
        ids = np.stack([X[:, :-1], U, X[:, 1:]], axis=-1).reshape(-1, 3)
        g.add_batch(fac.dynamics(A_d, B_d), ids, W_dyn, b=np.zeros((len(ids), n)))
        if objective:
            g.add_batch(fac.effort(m), U.reshape(-1), w.R, b=np.zeros((U.size, m)))
    else:
        known = np.asarray(known_inputs, dtype=np.float64).reshape(R, N, m)
        ids = np.stack([X[:, :-1], X[:, 1:]], axis=-1).reshape(-1, 2)
        g.add_batch(fac.dynamics_known_input(A_d), ids, W_dyn, b=(known @ B_d.T).reshape(-1, n))

    W_track = np.broadcast_to(w.Q, (R, len(ks), n, n)).copy()
    W_track[:, -1] = w.S
    if objective and plan.horizon_prior:
        g.add_batch(fac.horizon_prior(n), X[:, -1], plan.sigma_horizon ** -2 * eye, b=h)
    elif planning and objective:
        Rv = np.array([[g.id(i, "r", int(k)) for k in ks] for i in range(R)])
        sig = np.full(len(ks), w.sigma_reference)
        sig[0] = sig[-1] = w.sigma_reference_ends
        W_ref = np.tile((sig ** -2)[:, None, None] * eye, (R, 1, 1))
        g.add_batch(fac.reference_prior(n), Rv.reshape(-1), W_ref, b=refs.reshape(-1, n))
        g.add_batch(fac.plan_tracking(n), np.stack([X, Rv], axis=-1).reshape(-1, 2),
                    W_track.reshape(-1, n, n), b=np.zeros((X.size, n)))
    elif objective:
        g.add_batch(fac.tracking(n), X.reshape(-1), W_track.reshape(-1, n, n), b=refs.reshape(-1, n))

    if measurements is not None:
        # y_k = C x_k + v_k (docs/model.md): sensor nodes of dimension m_y, precision measurement_cov^-1
        C, m_y = spec.sensor, spec.m_y
        z = np.asarray(measurements["z"], dtype=np.float64)
        mask = np.asarray(measurements["mask"], dtype=bool)
        if np.any(mask[:, col < 0]):
            raise ValueError("a measurement at a step without a state variable (time.gaps)")
        Y, Xm, Z = [], [], []
        for i in range(R):
            for k in np.flatnonzero(mask[i]):
                Y.append(g.add_variable(i, "y", int(k), m_y, init=z[i, k]))
                Xm.append(X[i, col[k]])
                Z.append(z[i, k])
        if Y:
            g.add_batch(fac.sensor_prior(m_y), Y, sensor_precision(spec), b=np.array(Z))
            g.add_batch(fac.measurement(n, C), np.stack([Y, Xm], axis=-1), w.sigma_measurement ** -2 * np.eye(m_y),
                        b=np.zeros((len(Y), m_y)))

    if collide and R > 1:
        ids = _collision_ids(X, col, collision_pairs)
        g.add_batch(fac.Collision(n, spec.hinge_distance()), ids, w.sigma_collision ** -2 * np.eye(1))  # broadcast
    return g


def _collision_ids(X: np.ndarray, col: np.ndarray, pairs) -> np.ndarray:
    """The collision factors' variables (F, 2): (x_i,k, x_j,k) of every pair i < j at every state variable
    after the first (``pairs`` None), or of the rows (i, j, k) of ``pairs`` whose step k has one. ``X``
    (R, steps): the state variables; ``col``: each step's column in ``X`` (-1: none)."""
    if pairs is None:
        i, j = np.triu_indices(X.shape[0], 1)
        return np.stack([X[i][:, 1:], X[j][:, 1:]], axis=-1).reshape(-1, 2)
    P = np.asarray(pairs, dtype=np.int64).reshape(-1, 3)
    P = P[col[P[:, 2]] >= 0]
    return np.stack([X[P[:, 0], col[P[:, 2]]], X[P[:, 1], col[P[:, 2]]]], axis=-1)


def collision_rewired(graph: Graph, pairs) -> np.ndarray:
    """The variables (F, 2) of the collision factors that ``compile_spec(..., collision_pairs=pairs)`` would
    give the window ``graph`` (compiled by it with collision factors), in its order; its
    ``layout.window`` then names ``pairs``. The factors themselves are not changed: the engine holding
    the window swaps them (:meth:`~unigbp_bench.solvers.distributed.DistributedGBP.shift`)."""
    lay = graph.get_layout()
    if not any(b.name == "collision" for b in graph.batches) or "x" not in lay.steps:
        raise ValueError("collision_rewired needs a window compiled by compile_spec with collision factors")
    if lay.window is not None:
        graph.layout = dataclasses.replace(lay, window=dataclasses.replace(
            lay.window, collision_pairs=None if pairs is None else np.array(pairs, dtype=np.int64)))
    return _collision_ids(graph.ids("x"), _columns(lay.steps["x"], lay.horizon), pairs)
