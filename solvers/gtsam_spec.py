"""The independent GTSAM reference: a problem spec compiled straight into GTSAM's own factor graph.

The GBP engine solves the graph IR of :func:`unigbp_bench.graph.compile_spec`, whose residuals and
Jacobians are the templates of :mod:`unigbp_bench.factors`. This module is the *second compilation*
the project's "GBP matches GTSAM" claim rests on: it reads the :class:`~unigbp_bench.spec.Spec` (and
the same window arguments as ``compile_spec``) and writes every factor of docs/model.md, section 3,
again, from that page, with GTSAM's own factor types. It imports nothing from ``unigbp_bench.factors``
nor from the IR's compile step (``compile_spec``, ``seed_trajectory``, ``whitened_rows``); a bug in
either is then a disagreement between the two answers (tests/solvers/test_gtsam_spec.py mutates each
template and checks that it is seen).

Factors (keys ``gtsam.symbol(kind, index)``, kind ``x``, ``u``, ``r``, ``y``):

* start: ``PriorFactorVector(x_0, start)``, noise ``Isotropic.Sigma(n, sigma_start)`` or
  ``Gaussian.Covariance(start_cov)``;
* dynamics: ``JacobianFactor(x_k: -A_d, u_k: -B_d, x_k+1: I; b = 0)`` in a ``LinearContainerFactor``,
  ``Isotropic.Sigma(n, sigma_dynamics)`` (``Constrained.All(n)`` for hard dynamics);
  dynamics_known_input: ``JacobianFactor(x_k: -A_d, x_k+1: I; b = B_d u_k)``, the same noise;
* effort: ``PriorFactorVector(u_k, 0)``, ``Gaussian.Information(R)``;
* tracking: ``PriorFactorVector(x_k, ref_k)``, ``Gaussian.Information(Q)`` (``S`` at k = N);
* reference_prior: ``PriorFactorVector(r_k, seed_k)``, ``Isotropic.Sigma(n, sigma_reference)``
  (``sigma_reference_ends`` at k = 0 and N);
* plan_tracking: ``BetweenFactorVector(r_k, x_k, 0)`` (error x_k - r_k), ``Gaussian.Information(Q or S)``;
* sensor_prior: ``PriorFactorVector(y_k, z_k)``, ``Gaussian.Covariance(measurement_cov)``;
* measurement: ``JacobianFactor(y_k: I, x_k: -C; b = 0)``, ``Isotropic.Sigma(m_y, sigma_measurement)``;
* collision: the hinge of eq. (24) at d_s (:func:`hinge_radius`: r*, or 2.2 robot radii), :func:`hinge`
  (NumPy, every pair at once) and :func:`hinge_factor` (a ``CustomFactor``, only for ``method="lm"``);
* constant_velocity (gbpplanner's formulation): ``JacobianFactor(x_s: -F(dt), x_s': I; b = 0)`` for each gap
  dt between consecutive state variables, F(dt) = [[I, dt I], [0, I]], with the noise of
  ``Gaussian.Covariance(sigma_d^2 [[dt^3/3 I, dt^2/2 I], [dt^2/2 I, dt I]])`` (the covariance, not the
  IR's closed-form precision), whitened by that model's R (a JacobianFactor takes diagonal noise);
* horizon_prior: ``PriorFactorVector(x_N, h, Isotropic.Sigma(n, sigma_horizon))``, h from
  :func:`horizon_goal`; with it no plan variables and no tracking.

The state variables sit at ``spec.planner.variable_steps(N)`` (every step unless ``time.gaps``).

A_d = I + dt A and B_d = dt B are formed here from the spec's continuous-time A and B (forward Euler,
docs/model.md section 1). The planning seed is written here from docs/model.md section 3 (:func:`plan_seed`).

Optimisation:

* **No collision factors** (a linear graph): GTSAM's ``GaussNewtonOptimizer`` with
  ``GaussNewtonParams`` (one iteration: every factor is linear, one step is exact; multifrontal
  Cholesky, or multifrontal QR when a precision exceeds ``QR_ABOVE`` or Cholesky refuses). Measured on
  exp1 (1204 factors): 7.5 ms, of which ~2 ms are the optimizer's own error evaluations around the one
  ``linearize().optimize()`` step (5.2 ms); kept, for GTSAM's optimizer is the reference.
* **Collision hinges, ``method="gauss-newton"`` (the default)**: a hand-written Gauss-Newton loop with
  backtracking. Measured to be needed: ``GaussNewtonOptimizer`` on exp2 (hinges as ``CustomFactor``)
  takes full steps and cycles between two hinge active sets (0 and 17 active hinges, errors 45.8 and
  21919 in turn; with its default tolerances it stops after 2 iterations at 21919, where the minimum
  this loop finds is 9.96); the loop halves a step
  until the energy does not grow (Gauss-Newton's rule, the same as GBP's line search). Each iteration
  the linear factors are GTSAM's own linearisation (made once: they are linear) and the hinges are
  linearised in NumPy, all pairs at once; only the *active* hinges (d < r*) become ``JacobianFactor``
  rows (an inactive one has zero residual and zero Jacobian), so the Python work per iteration is one
  call per active hinge and no Python callback runs inside GTSAM. The energy of a trial step is
  0.5 |A x - b|^2 (A, b: GTSAM's whitened sparse Jacobian of the linear factors) plus the hinges'.
* **``method="lm"``**: GTSAM's ``LevenbergMarquardtOptimizer`` on the ``NonlinearFactorGraph`` of the
  native factors plus one :func:`hinge_factor` per pair (Python callbacks: slower, an independent check).
* **Repeated windows** (a receding planner: the same spec, horizon and collision pairs, a new t0 and
  start each control step): :class:`WindowCache` (kept per window structure by :func:`window_cache`,
  the default of :func:`solve_spec_gtsam`) builds and linearises the factors that do not move once
  (:func:`compile_window` builds them first, then the window's own), eliminates the inputs once, and
  per window adds only the start and reference priors and eliminates every variable no hinge touches;
  each Gauss-Newton iteration then eliminates only the states with the active hinges (multifrontal,
  GTSAM's COLAMD ordering) and back-substitutes. The same linear system as a fresh compile (tested),
  the same loop. Measured on exp2's modular closed loop (N = 50, 200 steps): 5.1 ms of compilation and
  23 ms of iterations (7.6 of them at ~3 ms) per control step before, 0.1 ms and 8.4-9.4 ms after.
  GN converges linearly where hinges are active (their curvature is not in its model): most of the
  iterations are there, whatever the start; ``initial=`` (the previous plan moved one step,
  :func:`unigbp_bench.graph.shift_values`) saves ~13 % of them over that run.

Variables get their keys here; they are matched to the IR graph's ids by (robot, kind, step) only at the
end (:func:`solve_spec_gtsam`), and a variable that one side has and the other has not is an error.
The covariances are GTSAM's marginals of the graph linearised at the solution
(:func:`unigbp_bench.solvers.gtsam_backend.marginal_covariances`: ``gtsam.Marginals``, or QR for stiff graphs).
"""

from __future__ import annotations

import functools
import time
import weakref
from collections import OrderedDict
from dataclasses import dataclass, field

import gtsam
import numpy as np
import scipy.sparse

from unigbp_bench.graph import Covariances, Graph, Solution
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers.gtsam_backend import (
    QR_ABOVE,
    SolverError,
    backtrack,
    initial_values,
    marginal_covariances,
    optimize_linear,
)
from unigbp_bench.solvers.gtsam_backend import refusal as _refused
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
# the compiler
# --------------------------------------------------------------------------------------------


@dataclass
class SpecFactorGraph:
    """One window of a spec as GTSAM factors (see the module docstring).

    Attributes
    ----------
    graph : gtsam.NonlinearFactorGraph
        Every linear factor (native factors and ``LinearContainerFactor``), soft and hard.
    hard : list
        The indices in ``graph`` of the hard (``Constrained``) dynamics factors.
    initial : gtsam.Values
        Initial values: x and r at the reference / seed, u at 0, y at its measurement.
    keys : dict (robot, kind, step) -> int
        The GTSAM key of every variable.
    order : ndarray of int
        All keys, sorted: the order of the stacked vectors this module works in.
    dims : ndarray of int
        The dimension of each key of ``order``.
    hinge_keys : ndarray of int (P, 2)
        The state keys (x_i,k, x_j,k) of each collision hinge.
    radius, sigma_collision : float
    n : int
        State dimension (the hinge reads the first two components).
    max_precision : float
        The largest entry of any factor's precision (chooses QR over Cholesky above ``QR_ABOVE``).
    window_factors : int
        How many of ``graph``'s factors, its last ones, move with the window (start prior, clamped-input
        dynamics, tracking / reference priors, sensor priors); the others are the same in every window
        of the same structure.
    """

    graph: gtsam.NonlinearFactorGraph
    hard: list
    initial: gtsam.Values
    keys: dict
    order: np.ndarray
    dims: np.ndarray
    hinge_keys: np.ndarray
    radius: float
    sigma_collision: float
    n: int
    max_precision: float
    window_factors: int = 0
    _offsets: np.ndarray | None = field(default=None, repr=False)
    _frame: _Frame | None = field(default=None, repr=False)

    @property
    def offsets(self) -> np.ndarray:
        if self._offsets is None:
            self._offsets = np.concatenate([[0], np.cumsum(self.dims)]).astype(np.int64)
        return self._offsets

    @functools.cached_property
    def key_list(self) -> list:
        """``order`` as a list of Python ints (what GTSAM's calls take)."""
        return [int(k) for k in self.order]

    @functools.cached_property
    def _where(self) -> dict:
        return {k: i for i, k in enumerate(self.key_list)}

    def flat(self, values) -> np.ndarray:
        """A ``gtsam.Values`` / ``VectorValues`` as one vector in ``order``."""
        if isinstance(values, gtsam.VectorValues):
            return np.asarray(values.vector(self.key_list), dtype=np.float64)
        parts = []
        chars = sorted({chr(gtsam.Symbol(int(k)).chr()) for k in self.order})
        for c in chars:  # Values keep sorted keys; one C++ call per kind
            parts.append(np.asarray(gtsam.utilities.extractVectors(values, c), dtype=np.float64).ravel())
        return np.concatenate(parts)

    def vector_values(self, flat: np.ndarray) -> gtsam.VectorValues:
        """A stacked vector in ``order`` as a ``gtsam.VectorValues``."""
        return self._filled(gtsam.VectorValues(), flat)

    def values(self, flat: np.ndarray) -> gtsam.Values:
        """A stacked vector in ``order`` as a ``gtsam.Values``."""
        return self._filled(gtsam.Values(), flat)

    def _filled(self, out, flat: np.ndarray):
        o = self.offsets
        for i, k in enumerate(self.order):
            out.insert(int(k), np.ascontiguousarray(flat[o[i]:o[i + 1]]))
        return out

    def state_index(self, keys: np.ndarray) -> np.ndarray:
        """Start of each state key's block in the stacked vector."""
        pos = np.searchsorted(self.order, np.asarray(keys, dtype=np.uint64).ravel())
        return self.offsets[pos].reshape(np.shape(keys))


def _information(W: np.ndarray):
    return gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(W, dtype=np.float64))


@dataclass
class _Frame:
    """The variables of one window structure (spec, horizon, which kinds, the measured steps): what stays
    the same when the window moves. ``X[i][k]``, ``U[i][k]``, ``Rk[i][k]`` are keys, ``Y`` maps
    (robot, step) to the sensor node's key; ``zero`` holds 0 for every key (the linear factors are
    linear about it)."""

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


def _frame(spec: Spec, N: int, *, has_u: bool, objective: bool, mask, hard_dynamics: bool) -> _Frame:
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
    A_d = np.eye(n) + spec.dt * np.asarray(spec.A, dtype=np.float64)  # forward Euler, docs/model.md section 1
    B_d = spec.dt * np.asarray(spec.B, dtype=np.float64)
    return _Frame(spec, N, n, m, planning, has_u, objective, hard_dynamics, A_d, B_d, X, U, Rk, Y, keys, dims, zero,
                  steps=steps, column=column, cv=cv)


def _dynamics_model(f: _Frame):
    return gtsam.noiseModel.Constrained.All(f.n) if f.hard_dynamics else \
        gtsam.noiseModel.Isotropic.Sigma(f.n, f.spec.weights.sigma_dynamics)


def _fixed_factors(f: _Frame, fg: gtsam.NonlinearFactorGraph, hard: list) -> list:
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


def _window_factors(f: _Frame, fg: gtsam.NonlinearFactorGraph, hard: list, *, t0: float, starts, start_cov,
                    measurements, known_inputs) -> tuple[list, np.ndarray]:
    """The factors that move with the window: start prior, dynamics with clamped inputs, tracking or
    reference priors (at the targets / planning seed of t0), sensor priors. Appended to ``fg``; returns
    their precisions and the targets (R, N+1, n) (the initial values of x and r)."""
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


def _window_args(spec: Spec, N: int, starts, measurements):
    R, n = len(spec.robots), spec.A.shape[0]
    starts = np.array([r.start for r in spec.robots], dtype=np.float64) if starts is None else \
        np.asarray(starts, dtype=np.float64).reshape(R, n)
    mask = None if measurements is None else np.asarray(measurements["mask"], dtype=bool).reshape(R, N + 1)
    return starts, mask


def _hinge_pairs(f: _Frame, collide: bool, collision_pairs) -> np.ndarray:
    R = len(f.X)
    if not (collide and R > 1):
        return np.zeros((0, 2), dtype=np.uint64)
    if collision_pairs is None:
        pairs = np.array([(i, j, k) for i in range(R) for j in range(i + 1, R) for k in f.steps[1:]],
                         dtype=np.int64).reshape(-1, 3)
    else:  # a pair at a step without a state variable (time.gaps) is left out
        pairs = np.array([p for p in np.asarray(collision_pairs, dtype=np.int64).reshape(-1, 3)
                          if int(p[2]) in f.column], dtype=np.int64).reshape(-1, 3)
    Xa = np.array(f.X, dtype=np.uint64)
    c = np.array([f.column[int(k)] for k in pairs[:, 2]], dtype=np.int64)
    return np.stack([Xa[pairs[:, 0], c], Xa[pairs[:, 1], c]], axis=1)


def _initial_flat(f: _Frame, order: np.ndarray, offsets: np.ndarray, refs: np.ndarray, measurements) -> np.ndarray:
    """The window's initial values in ``order``: x and r at the targets, u at 0, y at its measurement."""
    out = np.zeros(int(offsets[-1]))
    pos = {int(k): int(offsets[i]) for i, k in enumerate(order)}
    for grid in (f.X, f.Rk):
        if grid is not None:
            start = np.array([[pos[int(k)] for k in row] for row in grid])
            out[start[..., None] + np.arange(f.n)] = refs
    if f.Y:
        z = np.asarray(measurements["z"], dtype=np.float64)
        for (i, k), y in f.Y.items():
            out[pos[int(y)]:pos[int(y)] + len(z[i, k])] = z[i, k]
    return out


def compile_window(spec: Spec, *, t0: float = 0.0, starts=None, horizon: int | None = None, measurements=None,
                   known_inputs=None, collisions: bool | None = None, objective: bool = True, start_cov=None,
                   collision_pairs=None, hard_dynamics: bool = False) -> SpecFactorGraph:
    """One window of ``spec`` as GTSAM factors: the same arguments, and the same meaning, as
    :func:`unigbp_bench.graph.compile_spec` (docs/model.md sections 2-3), built independently of it.

    ``hard_dynamics`` makes the dynamics exact constraints (``noiseModel.Constrained.All``).
    Building loops over the factors once (GTSAM's API takes one factor at a time): first those that do
    not move with the window (dynamics, effort, plan_tracking, measurement), then those that do (start
    prior, clamped-input dynamics, tracking / reference priors, sensor priors; ``window_factors``
    counts them). :class:`WindowCache` builds the first kind once for repeated windows.
    """
    N = spec.horizon if horizon is None else int(horizon)
    starts, mask = _window_args(spec, N, starts, measurements)
    f = _frame(spec, N, has_u=known_inputs is None, objective=objective, mask=mask, hard_dynamics=hard_dynamics)
    fg, hard = gtsam.NonlinearFactorGraph(), []
    precisions = _fixed_factors(f, fg, hard)
    n_fixed = fg.size()
    more, refs = _window_factors(f, fg, hard, t0=t0, starts=starts, start_cov=start_cov, measurements=measurements,
                                 known_inputs=known_inputs)
    hinge_keys = _hinge_pairs(f, spec.collisions if collisions is None else bool(collisions), collision_pairs)
    if len(hinge_keys):
        precisions.append(spec.weights.sigma_collision ** -2)
    order = np.array(sorted(f.dims), dtype=np.uint64)
    dims = np.array([f.dims[int(k)] for k in order], dtype=np.int64)
    sg = SpecFactorGraph(graph=fg, hard=hard, initial=None, keys=f.keys, order=order, dims=dims,
                         hinge_keys=hinge_keys, radius=hinge_radius(spec),
                         sigma_collision=float(spec.weights.sigma_collision), n=f.n,
                         max_precision=max(precisions + more, default=0.0), window_factors=fg.size() - n_fixed)
    sg.initial = sg.values(_initial_flat(f, _init_index(f, order, sg.offsets), refs, measurements))
    f.fixed_precision = max(precisions, default=0.0)
    sg._frame = f
    return sg


# --------------------------------------------------------------------------------------------
# solving
# --------------------------------------------------------------------------------------------


def _gauss_newton_linear(sg: SpecFactorGraph, qr: bool, initial: gtsam.Values) -> gtsam.Values:
    """GTSAM's GaussNewtonOptimizer, one iteration (the graph is linear: one step is exact)."""
    for solver in (("MULTIFRONTAL_QR",) if qr else ("MULTIFRONTAL_CHOLESKY", "MULTIFRONTAL_QR")):
        params = gtsam.GaussNewtonParams()
        params.setMaxIterations(1)
        params.setLinearSolverType(solver)
        try:
            return gtsam.GaussNewtonOptimizer(sg.graph, initial, params).optimize()
        except RuntimeError as e:
            error = e
    raise _refused("solve the linear system", error)


def _sparse_rows(sg: SpecFactorGraph, gfg: gtsam.GaussianFactorGraph, csr: bool = True) -> tuple:
    """GTSAM's whitened sparse Jacobian of ``gfg`` as (A (rows, D) with columns in ``sg.order``, b); A is
    a CSR matrix, or (``csr=False``) :class:`_Triplets`."""
    D = int(sg.offsets[-1])
    if not gfg.size():
        return scipy.sparse.csr_matrix((0, D)), np.zeros(0)
    t = np.asarray(gfg.sparseJacobian_())
    # sparseJacobian_ numbers columns by the graph's sorted keys (1-based), the right-hand side last
    rows, cols, vals = t[0].astype(np.int64) - 1, t[1].astype(np.int64) - 1, t[2]
    where = np.searchsorted(sg.order, np.sort(np.asarray(gfg.keyVector(), dtype=np.uint64)))
    pos = sg.offsets[where]
    first = np.concatenate([[0], np.cumsum(sg.dims[where])])
    is_b = cols == first[-1]
    block = np.searchsorted(first, cols[~is_b], side="right") - 1
    col_map = pos[block] + cols[~is_b] - first[block]
    n_rows = int(rows.max()) + 1 if rows.size else 0
    b = np.bincount(rows[is_b], weights=vals[is_b], minlength=n_rows).astype(np.float64)
    if not csr:
        return _Triplets(rows[~is_b], col_map, vals[~is_b], n_rows), b
    return scipy.sparse.csr_array((vals[~is_b], (rows[~is_b], col_map)), shape=(n_rows, D)), b


@dataclass
class _Triplets:
    """A sparse matrix as (row, column, value) triplets, for ``A @ x`` only: no conversion to build
    (a window's own rows, a few hundred entries, change every window)."""

    rows: np.ndarray
    cols: np.ndarray
    vals: np.ndarray
    n_rows: int

    def __matmul__(self, x: np.ndarray) -> np.ndarray:
        return np.bincount(self.rows, weights=self.vals * x[self.cols], minlength=self.n_rows)


class _Energy:
    """The window's energy at stacked values x: GTSAM's whitened linear rows (of the soft linear factor
    graphs ``graphs``, or the precomputed ``rows`` (A, b)) plus the hinges."""

    def __init__(self, sg: SpecFactorGraph, *graphs: gtsam.GaussianFactorGraph, rows=(), csr: bool = True):
        self.parts = [*rows, *(_sparse_rows(sg, g, csr) for g in graphs)]
        self.ii, self.jj = sg.state_index(sg.hinge_keys[:, 0]), sg.state_index(sg.hinge_keys[:, 1])
        self.keys_i, self.keys_j = sg.hinge_keys[:, 0], sg.hinge_keys[:, 1]
        self.radius, self.w = sg.radius, sg.sigma_collision ** -2

    def hinges(self, x):
        pi = x[self.ii[:, None] + np.arange(2)]
        pj = x[self.jj[:, None] + np.arange(2)]
        return hinge(pi, pj, self.radius)

    def __call__(self, x) -> float:
        total = 0.0
        for A, b in self.parts:
            r = A @ x - b
            total += float(r @ r)
        h, _ = self.hinges(x)
        return 0.5 * total + 0.5 * self.w * float(h @ h)


def _hinge_rows(sg: SpecFactorGraph, energy: _Energy, x: np.ndarray) -> list:
    """The active hinges linearised at x as JacobianFactors on absolute values:
    h(x) ~ h(x0) + J (x - x0), i.e. rows J x = J x0 - h(x0).

    Every hinge is evaluated at once (:func:`hinge`) and every active one's Jacobian, right-hand side and
    keys are formed in one NumPy pass; what is left per active hinge is GTSAM's constructor (inactive
    hinges, most of a window's, cost nothing)."""
    h, g = energy.hinges(x)
    active = np.flatnonzero(h > 0.0)
    if not active.size:
        return []
    pi = x[energy.ii[active, None] + np.arange(2)]
    pj = x[energy.jj[active, None] + np.arange(2)]
    rhs = (np.einsum("pd,pd->p", g[active], pi - pj) - h[active])[:, None]
    J = np.zeros((active.size, 1, sg.n))
    J[:, 0, :2] = g[active]
    model = gtsam.noiseModel.Isotropic.Sigma(1, sg.sigma_collision)
    ki, kj = energy.keys_i[active].tolist(), energy.keys_j[active].tolist()
    return [gtsam.JacobianFactor(a, Ja, b, -Ja, r, model) for a, Ja, b, r in zip(ki, J, kj, rhs, strict=True)]


def _with(gfg: gtsam.GaussianFactorGraph, extra: list) -> gtsam.GaussianFactorGraph:
    out = gtsam.GaussianFactorGraph()
    out.push_back(gfg)
    for f in extra:
        out.push_back(f)
    return out


@dataclass
class _Result:
    flat: np.ndarray
    iterations: int
    converged: bool
    change: float
    history: list
    linear_at: object = None  # x -> the graph linearised at x (marginals); None: the graph is linear

    @property
    def gfg(self) -> gtsam.GaussianFactorGraph | None:
        """The graph linearised at the solution (None: linear)."""
        return None if self.linear_at is None else self.linear_at(self.flat)


def _gauss_newton(sg: SpecFactorGraph, lin: gtsam.GaussianFactorGraph, energy: _Energy, x: np.ndarray,
                  settings: GTSAMSettings, qr: bool, project_first: bool, reduced=None) -> _Result:
    """The backtracking Gauss-Newton loop of the module docstring, from stacked values ``x``: each
    iteration solves ``lin`` (the linear factors, linear about 0) with the active hinges linearised at x
    (GTSAM's elimination), then halves the step until the energy does not grow.

    ``reduced`` = (Bayes nets, remaining graph): ``lin`` with every variable that no hinge touches
    already eliminated (``eliminatePartialSequential``); each iteration then eliminates only the
    remaining graph (the states the hinges touch) with the hinge rows (multifrontal, GTSAM's COLAMD
    ordering: a time-major sequential order fills in every step's states of all robots) and
    back-substitutes the Bayes nets (last eliminated first): the same solution of the same system
    (eliminated in another order), for a fraction of the work."""
    def linear_at(x):
        return _with(lin, _hinge_rows(sg, energy, x))

    def solve(x):
        if reduced is None:
            return sg.flat(optimize_linear(linear_at(x), qr))
        bayes_nets, rest = reduced
        vv = optimize_linear(_with(rest, _hinge_rows(sg, energy, x)), qr)
        for bn in bayes_nets:
            vv = bn.optimize(vv)
        return sg.flat(vv)

    history, change, converged, iterations = [], np.inf, False, 0
    e_x = energy(x)
    for it in range(1, settings.max_iters + 1):
        iterations = it
        step = solve(x) - x
        # backtracking on the energy: a full step can cycle between hinge active sets; with hard
        # dynamics the first step projects onto the constraints (not in the soft energy): taken whole
        alpha, x, e_x = backtrack(lambda a, x=x, step=step: x + a * step, energy, e_x,
                                  full=project_first and it == 1)
        change = float(np.max(np.abs(alpha * step)))
        history.append(change)
        if change < settings.tol:
            converged = True
            break
    return _Result(x, iterations, converged, change, history, linear_at)


def _linear_parts(sg: SpecFactorGraph, lin: gtsam.GaussianFactorGraph, hard) -> gtsam.GaussianFactorGraph:
    """The soft factors of ``lin`` (those whose index is not in ``hard``)."""
    soft = gtsam.GaussianFactorGraph()
    hard = set(hard)
    for f in range(lin.size()):
        if f not in hard:
            soft.push_back(lin.at(f))
    return soft


def optimize(sg: SpecFactorGraph, settings: GTSAMSettings, initial: np.ndarray | None = None) -> _Result:
    """Solve the compiled window (see the module docstring for which optimiser runs when), from
    ``initial`` (stacked in ``sg.order``; default ``sg.initial``)."""
    qr = sg.max_precision > QR_ABOVE
    start = sg.initial if initial is None else sg.values(initial)
    if not len(sg.hinge_keys):
        vals = _gauss_newton_linear(sg, qr, start)
        return _Result(sg.flat(vals), 1, True, 0.0, [])
    lin = sg.graph.linearize(_zeros(sg))  # every factor of sg.graph is linear: exact
    energy = _Energy(sg, _linear_parts(sg, lin, sg.hard))
    x = sg.flat(start)
    if settings.method != "lm":
        return _gauss_newton(sg, lin, energy, x, settings, qr, project_first=bool(sg.hard))
    fg = gtsam.NonlinearFactorGraph(sg.graph)
    for a, b in sg.hinge_keys:
        fg.add(hinge_factor(int(a), int(b), sg.n, sg.radius, sg.sigma_collision))
    params = gtsam.LevenbergMarquardtParams()
    params.setMaxIterations(settings.max_iters)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    params.setErrorTol(0.0)
    if qr:
        params.setLinearSolverType("MULTIFRONTAL_QR")
    try:
        opt = gtsam.LevenbergMarquardtOptimizer(fg, start, params)
        x = sg.flat(opt.optimize())
    except RuntimeError as e:
        raise _refused("optimise the graph", e) from None

    def linear_at(x):
        return _with(lin, _hinge_rows(sg, energy, x))

    step = sg.flat(optimize_linear(linear_at(x), qr)) - x
    change = float(np.max(np.abs(step)))
    return _Result(x, opt.iterations(), change < settings.tol, change, [], linear_at)


def _zeros(sg: SpecFactorGraph) -> gtsam.Values:
    return sg.values(np.zeros(int(sg.offsets[-1])))


# --------------------------------------------------------------------------------------------
# repeated windows of one spec: what does not move, built once
# --------------------------------------------------------------------------------------------


class WindowCache:
    """Repeated windows of one spec and one window structure, solved by the backtracking Gauss-Newton
    loop with what does not move built once.

    A receding window (the modular controller's planner) keeps its spec, horizon, kinds of variables,
    measured steps and collision pairs from one control step to the next; only t0, the starts (and
    ``start_cov``), the measurements and the clamped inputs change. Built once from a first
    :func:`compile_window`: the keys and their order, GTSAM's linearisation of the factors that do not
    move (dynamics, effort, plan_tracking, measurement: one ``linearize`` call), their whitened sparse
    rows for the energy, the hinge pairs and the index maps of the initial values. Each window then
    adds only its own factors (:func:`_window_factors`, R (N + 2) here: start and reference priors),
    linearised by GTSAM in one call, and the loop runs as in :func:`optimize` on the same linear
    system a fresh :func:`compile_window` gives (tests/solvers/test_gtsam_spec.py checks both on
    sequences of windows).
    """

    def __init__(self, spec: Spec, sg: SpecFactorGraph):
        self.spec, self.layout = spec, sg
        f = sg._frame
        lin = sg.graph.linearize(f.zero)  # every factor is linear: exact
        n_fixed = sg.graph.size() - sg.window_factors
        hard = set(sg.hard)
        self.fixed, fixed_soft = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
        self.first = gtsam.GaussianFactorGraph()  # the first window's own factors
        for i in range(lin.size()):
            (self.fixed if i < n_fixed else self.first).push_back(lin.at(i))
            if i < n_fixed and i not in hard:
                fixed_soft.push_back(lin.at(i))
        self.first_hard = [i - n_fixed for i in sg.hard if i >= n_fixed]
        self.fixed_hard = any(i < n_fixed for i in sg.hard)
        self.fixed_rows = _sparse_rows(sg, fixed_soft)
        self.first_initial = sg.flat(sg.initial)
        self.init_index = _init_index(f, sg.order, sg.offsets)
        self.n_factors = sg.graph.size() + len(sg.hinge_keys)
        # the reduction: every variable no hinge touches eliminated before the iterations. The inputs
        # (only in dynamics and effort, which do not move) once here; the rest once per window
        touched = set(int(k) for k in np.unique(sg.hinge_keys))
        inputs = [int(k) for row in (f.U or []) for k in row]
        skip = touched | set(inputs)
        self.inner = _ordering(k for k in sg.key_list if k not in skip)
        self.inputs = None  # (Bayes net of u, the fixed factors with u eliminated)
        if inputs and not hard:
            try:
                qr = f.fixed_precision > QR_ABOVE
                self.inputs = self.fixed.eliminatePartialSequential(_ordering(inputs),
                                                                    *([gtsam.EliminateQR] if qr else []))
            except RuntimeError:
                self.inputs = None  # Cholesky refused: eliminated with the rest per window
                self.inner = _ordering(k for k in sg.key_list if k not in touched)
        elif inputs:
            self.inner = _ordering(k for k in sg.key_list if k not in touched)
        self._ir = (None, 0, None)  # (a weak reference to the IR graph, its variable count, its positions)
        self.fresh = True  # its own first window not solved yet

    def solve(self, settings: GTSAMSettings, initial: np.ndarray | None = None, window: dict | None = None) -> _Result:
        """The window given by ``window`` (the keywords of :func:`compile_window` other than those of the
        structure; None: the first window), from ``initial`` (stacked in ``layout.order``; default the
        window's own initial values: targets / seed, u = 0, y = z)."""
        sg, f = self.layout, self.layout._frame
        if window is None:
            own, own_hard, x0, precision = self.first, self.first_hard, self.first_initial, sg.max_precision
        else:
            starts, _ = _window_args(self.spec, f.N, window.get("starts"), window.get("measurements"))
            fg, own_hard = gtsam.NonlinearFactorGraph(), []
            more, refs = _window_factors(f, fg, own_hard, t0=float(window.get("t0", 0.0)), starts=starts,
                                         start_cov=window.get("start_cov"), measurements=window.get("measurements"),
                                         known_inputs=window.get("known_inputs"))
            own = fg.linearize(f.zero)
            x0 = _initial_flat(f, self.init_index, refs, window.get("measurements"))
            precision = max([f.fixed_precision, *more])
        lin = gtsam.GaussianFactorGraph()
        lin.push_back(self.fixed)
        lin.push_back(own)
        energy = _Energy(sg, _linear_parts(sg, own, own_hard), rows=[self.fixed_rows], csr=False)
        x = x0 if initial is None else np.asarray(initial, dtype=np.float64)
        qr, project_first = precision > QR_ABOVE, self.fixed_hard or bool(own_hard)
        return _gauss_newton(sg, lin, energy, x, settings, qr, project_first,
                             None if project_first else self._reduced(own, qr))

    def _reduced(self, own: gtsam.GaussianFactorGraph, qr: bool):
        """The window's system with every variable no hinge touches eliminated (see _gauss_newton), or
        None (hard constraints, or GTSAM refused: the whole graph each iteration, as optimize)."""
        function = [gtsam.EliminateQR] if qr else []
        nets, graph = [], gtsam.GaussianFactorGraph()
        if self.inputs is not None:
            nets.append(self.inputs[0])
            graph.push_back(self.inputs[1])
        else:
            graph.push_back(self.fixed)
        graph.push_back(own)
        try:
            if self.inner.size():
                bn, graph = graph.eliminatePartialSequential(self.inner, *function)
                nets.insert(0, bn)
        except RuntimeError:
            return None
        return nets, graph

    def positions(self, graph: Graph) -> np.ndarray:
        """:func:`_ir_positions` of ``graph`` (kept for the graph it was last asked for)."""
        ref, count, pos = self._ir
        if ref is None or ref() is not graph or count != graph.n_variables:
            pos = _ir_positions(graph, self.layout, self.n_factors)
            self._ir = (weakref.ref(graph), graph.n_variables, pos)
        elif self.n_factors != graph.n_factors:
            raise SolverError(f"the independent compilation has {self.n_factors} factors, the IR graph "
                              f"{graph.n_factors}")
        return pos


def _ordering(keys) -> gtsam.Ordering:
    out = gtsam.Ordering()
    for k in keys:
        out.push_back(int(k))
    return out


#: How many window structures :func:`window_cache` keeps (least recently used dropped first).
CACHE_SIZE = 4
_CACHES: OrderedDict = OrderedDict()
_MOVING = ("t0", "starts", "start_cov", "measurements", "known_inputs")  # what a window changes


def _structure(spec: Spec, hard_dynamics: bool, window: dict) -> tuple:
    """What a window shares with every other window of one :class:`WindowCache`."""
    pairs, meas = window.get("collision_pairs"), window.get("measurements")
    collisions = window.get("collisions")
    return (id(spec), spec.horizon if window.get("horizon") is None else int(window["horizon"]), bool(hard_dynamics),
            window.get("known_inputs") is None, bool(window.get("objective", True)),
            spec.collisions if collisions is None else bool(collisions),
            None if pairs is None else np.asarray(pairs, dtype=np.int64).tobytes(),
            None if meas is None else np.asarray(meas["mask"], dtype=bool).tobytes(),
            window.get("start_cov") is None)


def window_cache(spec: Spec, *, hard_dynamics: bool = False, cache: bool = True, **window) -> WindowCache:
    """The :class:`WindowCache` of this window's structure: the kept one (``cache``), else a new one
    built from ``compile_window(spec, **window)`` (kept when ``cache``)."""
    key = _structure(spec, hard_dynamics, window)
    entry = _CACHES.get(key) if cache else None
    if entry is not None and entry.spec is spec:
        _CACHES.move_to_end(key)
        return entry
    entry = WindowCache(spec, compile_window(spec, hard_dynamics=hard_dynamics, **window))
    if cache:
        _CACHES[key] = entry
        while len(_CACHES) > CACHE_SIZE:
            _CACHES.popitem(last=False)
    return entry


def _init_index(f: _Frame, order: np.ndarray, offsets: np.ndarray) -> dict:
    """Where the initial values of x, r (start of each block, (R, N+1)) and y go in the stacked vector."""
    pos = {int(k): int(offsets[i]) for i, k in enumerate(order)}
    grid = {name: np.array([[pos[int(k)] for k in row] for row in g], dtype=np.int64)
            for name, g in (("x", f.X), ("r", f.Rk)) if g is not None}
    return {"grid": grid, "y": [(i, k, pos[int(y)]) for (i, k), y in f.Y.items()], "total": int(offsets[-1]),
            "n": f.n}


def _initial_flat(f: _Frame, index: dict, refs: np.ndarray, measurements) -> np.ndarray:
    """The window's initial values, stacked: x and r at the targets, u at 0, y at its measurement."""
    out = np.zeros(index["total"])
    for start in index["grid"].values():
        out[start[..., None] + np.arange(index["n"])] = refs
    if index["y"]:
        z = np.asarray(measurements["z"], dtype=np.float64)
        for i, k, p in index["y"]:
            out[p:p + z.shape[-1]] = z[i, k]
    return out


# --------------------------------------------------------------------------------------------
# the answer on the IR graph's variables
# --------------------------------------------------------------------------------------------


def _ir_positions(graph: Graph, sg: SpecFactorGraph, n_factors: int | None = None) -> np.ndarray:
    """For each IR variable, the index of its key in ``sg.order`` (matched by (robot, kind, step));
    refuses when the two compilations do not have the same variables and the same number of factors
    (``n_factors``, default ``sg``'s)."""
    rob, kind, step = graph.robot, graph.kind, graph.step
    pos = np.empty(graph.n_variables, dtype=np.int64)
    where = sg._where
    for v in range(graph.n_variables):
        key = sg.keys.get((int(rob[v]), str(kind[v]), int(step[v])))
        if key is None:
            raise SolverError(f"the IR graph has variable {(int(rob[v]), str(kind[v]), int(step[v]))}, the "
                              "independent compilation of the spec has not")
        pos[v] = where[key]
    bad = np.flatnonzero(sg.dims[pos] != np.asarray(graph.dim, dtype=np.int64))
    if bad.size:
        v = int(bad[0])
        raise SolverError(f"variable {(int(rob[v]), str(kind[v]), int(step[v]))}: dimension {graph.dim[v]} in "
                          f"the IR, {sg.dims[pos[v]]} in the independent compilation")
    if len(sg.keys) != graph.n_variables:
        raise SolverError(f"the independent compilation has {len(sg.keys)} variables, the IR graph "
                          f"{graph.n_variables}")
    factors = sg.graph.size() + len(sg.hinge_keys) if n_factors is None else n_factors
    if factors != graph.n_factors:
        raise SolverError(f"the independent compilation has {factors} factors, the IR graph {graph.n_factors}")
    return pos


def _ir_index(sg: SpecFactorGraph, pos: np.ndarray) -> np.ndarray:
    """The stacked index in ``sg.order`` of each entry of the IR's stacked vector (variables at ``pos``)."""
    d = sg.dims[pos]
    starts = np.repeat(sg.offsets[pos] - np.concatenate([[0], np.cumsum(d)[:-1]]), d)
    return starts + np.arange(int(d.sum()))


def solve_spec_gtsam(spec: Spec, graph: Graph, settings: GTSAMSettings | None = None, *, covariances: bool = True,
                     initial=None, cache: bool = True, **window) -> Solution:
    """Solve one window of ``spec`` with the independent GTSAM compilation; the answer on ``graph``.

    Parameters
    ----------
    spec : Spec
    graph : Graph
        The IR graph of the same window (``compile_spec(spec, **window)``): only its variables
        (robot, kind, step) are read, to return the answer in its layout.
    settings : GTSAMSettings, optional
        ``method`` (``"gauss-newton"``: the backtracking loop; ``"lm"``: GTSAM's Levenberg-Marquardt),
        ``max_iters``, ``tol``, ``hard_dynamics``.
    covariances : bool
        Marginal covariances of every variable.
    initial : ndarray (total_dim,), optional
        Where the optimiser starts, in ``graph``'s layout (``graph.offsets``; e.g. the previous window's
        plan moved one step, :func:`unigbp_bench.graph.shift_values`); mapped to the GTSAM keys by
        (robot, kind, step). Default: the spec's own seed (x and r at the targets / planning seed, u at
        0, y at its measurement), as ``compile_window`` sets it. A linear window's answer does not
        depend on it (one exact step); with collision hinges a start near the answer saves iterations.
    cache : bool
        With collision hinges and ``method="gauss-newton"``: reuse what does not move between windows of
        the same structure (:class:`WindowCache`, :func:`window_cache`; the same linear systems as a
        fresh :func:`compile_window`). False builds everything for this call (what ``bench`` times).
    **window
        The window arguments of :func:`compile_window` (those of ``compile_spec``); settings fields
        (e.g. ``hard_dynamics=True``) are accepted here too.

    Returns
    -------
    Solution
        ``solver`` is ``"gtsam"`` (``"gtsam-hard"`` with hard dynamics); ``phases`` has ``build`` (the
        compilation from the spec: with a kept :class:`WindowCache` only the window's own factors),
        ``optimize`` and ``unpack`` seconds.
    """
    fields = set(GTSAMSettings.__dataclass_fields__)
    s = (settings or GTSAMSettings()).replace(**{k: window.pop(k) for k in list(window) if k in fields})
    t_start = time.perf_counter()
    collide = spec.collisions if window.get("collisions") is None else bool(window["collisions"])
    n_robots = len(spec.robots)
    hinges = collide and n_robots > 1 and (window.get("collision_pairs") is None or
                                           np.size(window["collision_pairs"]) > 0)
    if hinges and s.method == "gauss-newton":
        wc = window_cache(spec, hard_dynamics=s.hard_dynamics, cache=cache, **window)
        sg, positions = wc.layout, wc.positions
        own = None if wc.fresh else {k: window.get(k) for k in _MOVING}  # fresh: built for this window
        wc.fresh = False
        run = lambda x0: wc.solve(s, x0, own)  # noqa: E731
    else:
        sg = compile_window(spec, hard_dynamics=s.hard_dynamics, **window)
        positions = functools.partial(_ir_positions, sg=sg)
        run = lambda x0: optimize(sg, s, x0)  # noqa: E731
    pos = positions(graph)
    idx = _ir_index(sg, pos)
    x0 = None
    if initial is not None:  # the IR's layout -> the stacked keys
        x0 = np.empty(idx.size)
        x0[idx] = initial_values(graph, initial)
    t_build = time.perf_counter()
    res = run(x0)
    t_opt = time.perf_counter()
    values = res.flat[idx]
    cov = None
    if covariances:
        gfg = res.gfg if res.gfg is not None else sg.graph.linearize(sg.initial)  # linear: any point
        covs = marginal_covariances(gfg, sg.vector_values(res.flat), sg.key_list, sg.max_precision > QR_ABOVE)
        cov = Covariances.from_list([covs[p] for p in pos])
    t_end = time.perf_counter()
    return Solution(graph=graph, values=values, cov=cov, iterations=res.iterations, converged=res.converged,
                    final_change=res.change, seconds=t_end - t_start,
                    solver="gtsam" + ("-hard" if s.hard_dynamics else ""), history=res.history,
                    phases={"build": t_build - t_start, "optimize": t_opt - t_build, "unpack": t_end - t_opt})


def has_window(graph: Graph) -> bool:
    """Whether ``graph`` came from ``compile_spec`` unchanged (its layout keeps the window's arguments),
    so that the independent compilation, given the spec, can build the same window."""
    lay = graph.layout
    return lay is not None and lay.window is not None


def solve_window(graph: Graph, settings: GTSAMSettings | None = None, *, spec: Spec, covariances: bool = True,
                 initial=None, cache: bool = True, **overrides) -> Solution:
    """:func:`solve_spec_gtsam` on the window ``graph`` was compiled from (``graph.layout.window``), of
    ``spec`` (the spec ``graph`` was compiled from: the graph does not point back at it).

    ``initial`` (a (total_dim,) vector in ``graph``'s layout, e.g. the previous plan moved one step:
    :func:`unigbp_bench.graph.shift_values`) is where Gauss-Newton starts, default the spec's seed;
    ``cache`` keeps what does not move between windows of one structure (:class:`WindowCache`): a
    receding window retargeted in place (:func:`unigbp_bench.graph.retarget`) is compiled once and each
    later window adds only its start and reference priors.

    Raises ValueError for a graph without one (hand-built, or changed by a study): solve those with
    :func:`unigbp_bench.solvers.gtsam_backend.solve_gtsam_ir`.
    """
    if not has_window(graph):
        raise ValueError("this graph was not compiled from a spec by compile_spec (or was changed since): "
                         "the independent GTSAM compilation needs the spec and the window; use gtsam-ir")
    lay = graph.layout
    if lay.robots != spec.n_robots or lay.mode != spec.mode:
        raise ValueError(f"spec {spec.name!r} ({spec.n_robots} robots, {spec.mode}) is not the spec this graph "
                         f"was compiled from ({lay.robots} robots, {lay.mode})")
    return solve_spec_gtsam(spec, graph, settings, covariances=covariances, initial=initial,
                            cache=cache, **lay.window.kwargs(), **overrides)
