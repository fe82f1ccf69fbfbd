"""The factors of docs/model.md section 3 written again with GTSAM's native types, and their maths.

Owns the maths written from docs/model.md (the planning seed :func:`plan_seed`, the hinge distance
:func:`hinge_radius`, the horizon goal :func:`horizon_goal`, the collision hinge :func:`hinge` and its
``CustomFactor`` :func:`hinge_factor`), the variables of one window structure (:class:`Frame`, built by
:func:`build_frame`: every key and its dimension), and the two factor builders: :func:`add_fixed_factors`
(the factors whose numbers do not depend on where the window is) and :func:`add_window_factors` (those that
move with it). The GTSAM form of every factor is listed in :mod:`unigbp_bench.solvers.gtsam_spec`.

Nothing here reads ``unigbp_bench.factors`` or the IR's compile step: these are the second writing of the
model that the reference rests on.
"""

from __future__ import annotations

from dataclasses import dataclass, field

import gtsam
import numpy as np

from unigbp_bench.spec import Spec

#: Below this distance (m) the hinge's direction is undefined and the unit vector +x is used (docs/model.md).
HINGE_EPS = 1e-12


# --------------------------------------------------------------------------------------------
# the maths, from docs/model.md
# --------------------------------------------------------------------------------------------


def plan_seed(spec: Spec, robot: int, t0: float, start: np.ndarray, horizon: int) -> np.ndarray:
    """seed_k of docs/model.md section 3, shape (N+1, n): the robot's reference at t0 + k dt when it
    has one; else the straight line from the start position to the goal at constant velocity, with
    zero velocity at k = N."""
    rob = spec.robots[robot]
    times = t0 + spec.dt * np.arange(horizon + 1)
    if rob.reference is not None:
        return np.asarray(rob.reference(times), dtype=np.float64)
    p0 = np.asarray(start, dtype=np.float64)[:2]
    goal = np.asarray(rob.goal, dtype=np.float64)
    s = np.linspace(0.0, 1.0, horizon + 1)[:, None]
    out = np.zeros((horizon + 1, 4))
    out[:, :2] = (1.0 - s) * p0 + s * goal
    out[:-1, 2:] = (goal - p0) / (horizon * spec.dt)
    return out


def discretised(spec: Spec) -> tuple[np.ndarray, np.ndarray]:
    """(A_d, B_d) of the spec's continuous A, B at its dt, computed here (docs/model.md section 1): forward
    Euler I + dt A, dt B; or the zero-order hold by its power series, B_d = sum_k A^k dt^(k+1) / (k+1)! B and
    A_d = I + A (that sum without B), exact for the double integrator (A^2 = 0) after two terms."""
    A, B, dt = np.asarray(spec.A, dtype=np.float64), np.asarray(spec.B, dtype=np.float64), float(spec.dt)
    n = A.shape[0]
    if spec.discretisation == "euler":
        return np.eye(n) + dt * A, dt * B
    if np.abs(dt * A).sum(axis=0).max() > 10.0:  # the series would lose digits: the matrix exponential
        from scipy.linalg import expm
        M = np.zeros((n + B.shape[1],) * 2)
        M[:n, :n], M[:n, n:] = A, B
        E = expm(dt * M)
        return E[:n, :n], E[:n, n:]
    phi, term = np.zeros((n, n)), dt * np.eye(n)  # phi = sum_k A^k dt^(k+1) / (k+1)!
    for k in range(1, 200):
        phi += term
        term = term @ A * (dt / (k + 1))
        if np.abs(term).max() <= 1e-17 * np.abs(phi).max():  # zero for a nilpotent A (the double integrator)
            break
    return np.eye(n) + A @ phi, phi @ B


def hinge_radius(spec: Spec) -> float:
    """d_s (m) of docs/model.md section 3: r* (``weights.safety_radius``), or 2.2 robot radii when
    ``planner.hinge_distance = "robot_radius"``."""
    w = spec.weights
    return float(w.safety_radius if spec.planner.hinge_distance == "safety_radius" else 2.2 * w.robot_radius)


def horizon_goal(spec: Spec, starts: np.ndarray, horizon: int) -> np.ndarray:
    """h of docs/model.md section 3, (R, 4): each robot's position after moving from its start straight to
    its goal (``goal``, else the end of its line reference) at ``planner.max_speed`` for the window's
    horizon * dt seconds, stopping there; its velocity along the same direction at min(max_speed, the
    remaining distance / 1 s)."""
    out = np.zeros((len(spec.robots), 4))
    vmax = spec.planner.max_speed
    for i, rob in enumerate(spec.robots):
        goal = np.asarray(rob.goal if rob.goal is not None else rob.reference.end, dtype=np.float64)
        p0 = np.asarray(starts[i][:2], dtype=np.float64)
        dist = float(np.hypot(*(goal - p0)))
        e = (goal - p0) / dist if dist > 0 else np.zeros(2)
        out[i, :2] = p0 + min(dist, vmax * horizon * spec.dt) * e
        out[i, 2:] = min(vmax, float(np.hypot(*(goal - out[i, :2])))) * e
    return out


def hinge(p_i: np.ndarray, p_j: np.ndarray, radius: float) -> tuple[np.ndarray, np.ndarray]:
    """The collision hinge of docs/model.md (paper eq. 24) for P pairs at once.

    Parameters
    ----------
    p_i, p_j : ndarray (P, 2)
        Positions of the two robots.
    radius : float
        r* (m).

    Returns
    -------
    h : ndarray (P,)
        max(0, 1 - d / r*), d = |p_i - p_j|.
    grad_i : ndarray (P, 2)
        dh/dp_i = -(p_i - p_j) / (r* d) where d < r* (0 elsewhere); dh/dp_j = -grad_i. Below
        :data:`HINGE_EPS` the direction p_i - p_j is replaced by +x.
    """
    delta = np.asarray(p_i, dtype=np.float64) - np.asarray(p_j, dtype=np.float64)
    dist = np.hypot(delta[:, 0], delta[:, 1])
    h = np.clip(1.0 - dist / radius, 0.0, None)
    tiny = dist < HINGE_EPS
    direction = delta / np.where(tiny, 1.0, dist)[:, None]
    direction[tiny] = (1.0, 0.0)
    grad_i = -direction / radius
    grad_i[dist >= radius] = 0.0
    return h, grad_i


def hinge_factor(key_i: int, key_j: int, n: int, radius: float, sigma: float) -> gtsam.CustomFactor:
    """One collision hinge as a ``gtsam.CustomFactor`` on (x_i,k, x_j,k) (n-dimensional states), error
    h and Jacobians from :func:`hinge`, noise ``Isotropic.Sigma(1, sigma)``."""

    def error(this, values, H):
        xi, xj = values.atVector(this.keys()[0]), values.atVector(this.keys()[1])
        h, g = hinge(xi[None, :2], xj[None, :2], radius)
        if H is not None:
            Ji = np.zeros((1, n))
            Ji[0, :2] = g[0]
            H[0], H[1] = Ji, -Ji
        return h

    return gtsam.CustomFactor(gtsam.noiseModel.Isotropic.Sigma(1, sigma), [int(key_i), int(key_j)], error)


# --------------------------------------------------------------------------------------------
# the variables of one window structure, and the factor builders
# --------------------------------------------------------------------------------------------


def _information(W: np.ndarray):
    return gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(W, dtype=np.float64))


@dataclass
class Frame:
    """The variables of one window structure (spec, horizon, which kinds, the measured steps): what stays
    the same when the window moves.

    ``X[i][c]``, ``U[i][k]``, ``Rk[i][c]`` are keys (``c`` indexes ``steps``, the state variables' steps),
    ``Y`` maps (robot, step) to the sensor node's key, ``keys`` maps (robot, kind, step) to every key and
    ``dims`` each key to its dimension; ``zero`` holds 0 for every key (the linear factors are linear
    about it). ``fixed_precision`` is the largest precision entry of the factors that do not move (set by
    :func:`unigbp_bench.solvers.gtsam_spec.compile_window`).
    """

    spec: Spec
    N: int
    n: int
    m: int
    planning: bool
    has_u: bool
    objective: bool
    hard_dynamics: bool
    A_d: np.ndarray
    B_d: np.ndarray
    X: list
    U: list | None
    Rk: list | None
    Y: dict
    keys: dict
    dims: dict
    zero: gtsam.Values
    fixed_precision: float = 0.0  # the largest precision entry of the factors that do not move
    steps: list = field(default_factory=list)  # the steps of X[i][c], c = 0..M
    column: dict = field(default_factory=dict)  # step -> c
    cv: bool = False  # constant-velocity dynamics (no inputs)


def build_frame(spec: Spec, N: int, *, has_u: bool, objective: bool, mask, hard_dynamics: bool) -> Frame:
    """The :class:`Frame` of a window of ``spec`` with horizon ``N``: inputs as variables (``has_u``; not
    with constant-velocity dynamics), the objective's factors (``objective``: plan variables when
    planning without a horizon prior), a sensor node at each step of ``mask`` (R, N+1) (None: none).

    Raises ValueError for constant-velocity dynamics with clamped inputs, or a measurement at a step
    without a state variable (``time.gaps``).
    """
    R, n, m = len(spec.robots), spec.A.shape[0], spec.B.shape[1]
    planning = spec.mode == "planning"
    keys, dims = {}, {}

    def var(robot, kind, step, dim, index):
        k = gtsam.symbol(kind, index)
        keys[(robot, kind, step)] = k
        dims[k] = dim
        return k

    plan = spec.planner
    steps = [int(k) for k in plan.variable_steps(N)]  # the state variables' steps (time.gaps)
    cv = plan.dynamics == "constant_velocity"
    if cv and not has_u:
        raise ValueError("constant-velocity dynamics have no inputs to clamp (known_inputs)")
    has_u = has_u and not cv
    X = [[var(i, "x", k, n, i * (N + 1) + k) for k in steps] for i in range(R)]
    U = [[var(i, "u", k, m, i * N + k) for k in range(N)] for i in range(R)] if has_u else None
    Rk = [[var(i, "r", k, n, i * (N + 1) + k) for k in steps] for i in range(R)] \
        if planning and objective and not plan.horizon_prior else None
    m_y = np.asarray(spec.sensor).shape[0]
    column = {k: c for c, k in enumerate(steps)}
    if mask is not None and any(int(k) not in column for i in range(R) for k in np.flatnonzero(mask[i])):
        raise ValueError("a measurement at a step without a state variable (time.gaps)")
    Y = {} if mask is None else {(i, int(k)): var(i, "y", int(k), m_y, i * (N + 1) + int(k))
                                 for i in range(R) for k in np.flatnonzero(mask[i])}
    zero = gtsam.Values()
    for k, d in dims.items():
        zero.insert(k, np.zeros(d))
    A_d, B_d = discretised(spec)
    return Frame(spec, N, n, m, planning, has_u, objective, hard_dynamics, A_d, B_d, X, U, Rk, Y, keys, dims, zero,
                 steps=steps, column=column, cv=cv)


def _dynamics_model(f: Frame):
    return gtsam.noiseModel.Constrained.All(f.n) if f.hard_dynamics else \
        gtsam.noiseModel.Isotropic.Sigma(f.n, f.spec.weights.sigma_dynamics)


def add_fixed_factors(f: Frame, fg: gtsam.NonlinearFactorGraph, hard: list) -> list:
    """The factors whose numbers do not depend on where the window is (t0, starts, measurements, clamped
    inputs): dynamics with inputs, effort, plan_tracking, measurement. Appended to ``fg`` (the indices of
    hard ones to ``hard``); returns their precisions."""
    w, R, N, n, m = f.spec.weights, len(f.X), f.N, f.n, f.m
    eye_n, precisions = np.eye(n), []

    def linear(*terms_b_model):  # a JacobianFactor in a LinearContainerFactor (linear about 0)
        fg.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(*terms_b_model), f.zero))

    # dynamics x_{k+1} = A_d x_k + B_d u_k (+ noise)
    dyn = _dynamics_model(f)
    if not f.hard_dynamics:
        precisions.append(w.sigma_dynamics ** -2)
    negA, negB = np.ascontiguousarray(-f.A_d), np.ascontiguousarray(-f.B_d)
    if f.cv:  # white-noise acceleration between consecutive state variables, dt their gap
        sigma, q = f.spec.planner.sigma_acceleration, n // 2
        for c in range(len(f.steps) - 1):
            dt = (f.steps[c + 1] - f.steps[c]) * f.spec.dt
            trans = np.eye(n)
            trans[:q, q:] = dt * np.eye(q)
            cov = sigma ** 2 * np.kron(np.array([[dt ** 3 / 3, dt ** 2 / 2], [dt ** 2 / 2, dt]]), np.eye(q))
            # a JacobianFactor takes a diagonal noise model: whiten by GTSAM's square-root information R
            # of the covariance model (R^T R = cov^-1), then unit noise
            Rw = np.asarray(gtsam.noiseModel.Gaussian.Covariance(cov).R(), dtype=np.float64)
            precisions.append(float(np.max(np.linalg.solve(cov, np.eye(n)))))
            unit = gtsam.noiseModel.Unit.Create(n)
            for i in range(R):
                linear(f.X[i][c], np.ascontiguousarray(-Rw @ trans), f.X[i][c + 1], np.ascontiguousarray(Rw),
                       np.zeros(n), unit)
    if f.has_u:
        for i in range(R):
            for k in range(N):
                if f.hard_dynamics:
                    hard.append(fg.size())
                linear(f.X[i][k], negA, f.U[i][k], negB, f.X[i][k + 1], eye_n, np.zeros(n), dyn)
    if f.objective:
        track = [_information(W) for W in (w.Q, w.S)]
        precisions += [float(np.max(w.Q)), float(np.max(w.S))]
        if f.has_u:
            effort = _information(w.R)
            precisions.append(float(np.max(w.R)))
            for i in range(R):
                for k in range(N):
                    fg.add(gtsam.PriorFactorVector(f.U[i][k], np.zeros(m), effort))
        if f.Rk is not None:
            for i in range(R):
                for c, k in enumerate(f.steps):
                    fg.add(gtsam.BetweenFactorVector(f.Rk[i][c], f.X[i][c], np.zeros(n), track[k == N]))
    if f.Y:
        C = np.ascontiguousarray(f.spec.sensor, dtype=np.float64)
        m_y = C.shape[0]
        meas = gtsam.noiseModel.Isotropic.Sigma(m_y, w.sigma_measurement)
        cov = f.spec.noise.measurement_covariance()
        precisions += [float(np.max(np.linalg.solve(cov, np.eye(m_y)))), w.sigma_measurement ** -2]
        negC, eye_y = np.ascontiguousarray(-C), np.eye(m_y)
        for (i, k), y in f.Y.items():
            linear(y, eye_y, f.X[i][f.column[k]], negC, np.zeros(m_y), meas)
    return precisions


def add_window_factors(f: Frame, fg: gtsam.NonlinearFactorGraph, hard: list, *, t0: float, starts, start_cov,
                       measurements, known_inputs) -> tuple[list, np.ndarray]:
    """The factors that move with the window: start prior, dynamics with clamped inputs, tracking or
    reference priors (at the targets / planning seed of t0), sensor priors. Appended to ``fg`` (the indices
    of hard ones to ``hard``); returns their precisions and the targets (R, M+1, n) at the state
    variables' steps (the initial values of x and r)."""
    spec, w, R, N, n = f.spec, f.spec.weights, len(f.X), f.N, f.n
    precisions = []
    if spec.planner.horizon_prior:
        h = horizon_goal(spec, starts, N)
        refs = starts[:, None] + (h - starts)[:, None] * (np.asarray(f.steps) / N)[None, :, None]
    else:
        refs = np.array([plan_seed(spec, i, t0, starts[i], N) if f.planning else
                         np.asarray(spec.robots[i].reference(t0 + spec.dt * np.arange(N + 1)), dtype=np.float64)
                         for i in range(R)])[:, f.steps]
    # start prior
    if start_cov is None:
        model = gtsam.noiseModel.Isotropic.Sigma(n, w.sigma_start)
        precisions.append(w.sigma_start ** -2)
    for i in range(R):
        if start_cov is not None:
            cov = np.asarray(start_cov, dtype=np.float64)[i]
            model = gtsam.noiseModel.Gaussian.Covariance(np.ascontiguousarray(0.5 * (cov + cov.T)))
            precisions.append(float(np.max(np.linalg.solve(cov, np.eye(n)))))
        fg.add(gtsam.PriorFactorVector(f.X[i][0], starts[i], model))
    if not f.has_u and not f.cv:  # dynamics_known_input: x_{k+1} = A_d x_k + B_d u_k, u_k given
        dyn, negA, eye_n = _dynamics_model(f), np.ascontiguousarray(-f.A_d), np.eye(n)
        known = np.asarray(known_inputs, dtype=np.float64).reshape(R, N, f.m)
        for i in range(R):
            for k in range(N):
                if f.hard_dynamics:
                    hard.append(fg.size())
                fg.add(gtsam.LinearContainerFactor(gtsam.JacobianFactor(
                    f.X[i][k], negA, f.X[i][k + 1], eye_n, f.B_d @ known[i, k], dyn), f.zero))
    if f.objective and spec.planner.horizon_prior:
        model = gtsam.noiseModel.Isotropic.Sigma(n, spec.planner.sigma_horizon)
        precisions.append(spec.planner.sigma_horizon ** -2)
        for i in range(R):
            fg.add(gtsam.PriorFactorVector(f.X[i][-1], h[i], model))
    elif f.objective:
        if f.planning:
            mid = gtsam.noiseModel.Isotropic.Sigma(n, w.sigma_reference)
            ends = gtsam.noiseModel.Isotropic.Sigma(n, w.sigma_reference_ends)
            precisions += [w.sigma_reference ** -2, w.sigma_reference_ends ** -2]
            for i in range(R):
                for c, k in enumerate(f.steps):
                    fg.add(gtsam.PriorFactorVector(f.Rk[i][c], refs[i, c], ends if k in (0, N) else mid))
        else:
            track = [_information(W) for W in (w.Q, w.S)]
            for i in range(R):
                for c, k in enumerate(f.steps):
                    fg.add(gtsam.PriorFactorVector(f.X[i][c], refs[i, c], track[k == N]))
    if f.Y:
        z = np.asarray(measurements["z"], dtype=np.float64)
        sensor = gtsam.noiseModel.Gaussian.Covariance(
            np.ascontiguousarray(spec.noise.measurement_covariance(), dtype=np.float64))
        for (i, k), y in f.Y.items():
            fg.add(gtsam.PriorFactorVector(y, z[i, k], sensor))
    return precisions, refs
