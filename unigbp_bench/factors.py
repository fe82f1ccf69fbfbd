"""Factor templates: the maths of every factor, in one place (docs/model.md#3-factors).

A factor on variables (v_1, ..., v_k) has a residual rho(v) in R^d and a precision W (d, d); its
energy is 0.5 * rho^T W rho. A *template* gives the residual and its Jacobians for a whole batch
of factors at once; the GBP engine and the ``gtsam-ir`` cross-check call this code. The GTSAM reference
(``unigbp_bench.solvers.gtsam_spec``) does not: it compiles the spec again into GTSAM's own factors, so
that a mistake here shows as a disagreement (docs/model.md, "which code each backend runs").

Linear factors have rho = sum_j J_j v_j - b with constant blocks J_j (d, d_j), shared by the batch,
and a target b (F, d) per factor. The collision hinge is the one nonlinear template.

Batch conventions: ``xs[j]`` is (F, d_j), the values of slot j for the F factors of a batch;
``params`` holds per-factor arrays with leading dimension F.

| template            | slots              | residual                       | precision W            |
|---------------------|--------------------|--------------------------------|------------------------|
| start               | x_0                | x_0 - start                    | sigma_start^-2 I       |
| dynamics            | x_k, u_k, x_{k+1}  | x_{k+1} - A_d x_k - B_d u_k    | sigma_dynamics^-2 I    |
| dynamics_known_input| x_k, x_{k+1}       | x_{k+1} - A_d x_k - B_d u_k    | sigma_dynamics^-2 I    |
| effort              | u_k                | u_k                            | R                      |
| tracking            | x_k                | x_k - ref_k                    | Q (k < N), S (k = N)   |
| reference_prior     | r_k                | r_k - seed_k                   | sigma_reference^-2 I   |
| plan_tracking       | x_k, r_k           | x_k - r_k                      | Q (k < N), S (k = N)   |
| sensor_prior        | y_k                | y_k - z_k                      | measurement_cov^-1     |
| measurement         | y_k, x_k           | y_k - C x_k                    | sigma_measurement^-2 I |
| collision           | x_i,k, x_j,k       | max(0, 1 - |p_i - p_j| / d_s)  | sigma_collision^-2     |
| constant_velocity   | x_s, x_s'          | x_s' - F(dt) x_s               | Q(dt)^-1, see below    |
| horizon_prior       | x_N                | x_N - h                        | sigma_horizon^-2 I     |

d_s is r* (``weights.safety_radius``) in the paper's formulation and 2.2 r (``weights.robot_radius``) in
gbpplanner's (``planner.hinge_distance``). The last two rows are gbpplanner's formulation
(``model.formulation = "gbpplanner"``): state variables at steps s with gaps dt = (s' - s) * time.dt, no
inputs, white-noise-acceleration dynamics F(dt) = [[I, dt I], [0, I]] with the precision
Q(dt)^-1 = sigma_d^-2 [[12/dt^3 I, -6/dt^2 I], [-6/dt^2 I, 4/dt I]] (Q(dt) = sigma_d^2 [[dt^3/3 I, dt^2/2 I],
[dt^2/2 I, dt I]] is the covariance that acceleration noise of density sigma_d^2 accumulates over dt), and
the horizon prior h: where the robot would be at the end of the window going straight to its goal at
``planner.max_speed`` (docs/model.md#3-factors).
"""

from __future__ import annotations

from dataclasses import dataclass, field
from functools import cached_property

import numpy as np

from unigbp_bench import hinge


class Template:
    """Base class: a residual and its Jacobians, batched over factors.

    Attributes
    ----------
    name : str
        The template's name (the IR and the reports use it).
    kinds : tuple of str
        The variable kind of each slot (``"x"``, ``"u"``, ``"r"``, ``"y"``).
    dims : tuple of int
        The dimension of each slot.
    dim : int
        The residual dimension d.
    linear : bool
        True when the Jacobians do not depend on the values.
    silent_where_zero : bool
        A factor whose residual is zero has zero Jacobians too (a hinge out of contact): rows at a point
        are computed only for the factors with a residual (default False).
    """

    name: str
    kinds: tuple[str, ...]
    dims: tuple[int, ...]
    dim: int
    linear: bool
    silent_where_zero: bool = False

    @property
    def arity(self) -> int:
        return len(self.kinds)

    def residual(self, xs: list[np.ndarray], params: dict) -> np.ndarray:
        """Residuals rho, shape (F, d)."""
        raise NotImplementedError

    def jacobians(self, xs: list[np.ndarray], params: dict) -> list[np.ndarray]:
        """d rho / d v_j for every slot j, each of shape (F, d, d_j)."""
        raise NotImplementedError

    def coordinates(self) -> np.ndarray | None:
        """P (k, D), D the slots' dimensions side by side, when the residual depends on the slots' values
        v only through the k coordinates p = P v (the hinge: the relative position p_i - p_j, k = 2);
        None otherwise. :meth:`in_coordinates` then gives the residual as a function of p."""
        return None

    def in_coordinates(self, p: np.ndarray, params: dict, derivatives: bool = True):
        """The residual as a function of the coordinates p (F, k) of :meth:`coordinates`: rho (F, d), its
        Jacobian d rho / d p (F, d, k) and its Hessian (F, d, k, k) (at a kink, the hinge's at contact,
        those of the side p is on; ``derivatives`` False: rho, None, None). The energy 0.5 rho^T W rho
        then has the exact Hessian J^T W J + sum_a (W rho)_a H_a in p; Gauss-Newton keeps the first
        term, the ``cluster`` schedule's step in these coordinates both
        (:mod:`~unigbp_bench.solvers.gbp.cluster`)."""
        raise NotImplementedError

    def silent_along(self, xs: list[np.ndarray], steps: list[np.ndarray], params: dict) -> np.ndarray:
        """(F,) bool: the factors whose residual is zero at every xs + alpha steps, alpha in [0, 1]
        (a hinge too far from contact to reach it along the step), which a line search's energy can leave
        out; ``xs`` and ``steps`` per slot as for :meth:`residual`. Default: none known."""
        return np.zeros(xs[0].shape[0], dtype=bool)

    def rows_in_place(self, point: np.ndarray, ids: np.ndarray, W: np.ndarray, params: dict):
        """The whitened rows of :func:`~unigbp_bench.graph.rows.whitened_rows` for factors on the variables
        ``ids`` (F, k) with one precision ``W`` (d, d), read from padded values ``point`` (V, Dv) in place (a
        compiled path that gathers nothing), compact: (A, c, live), the rows (m, d, D) and (m, d) of the
        factors ``live`` (m,) alone (ascending), every other factor's rows zero. Default None: no such path."""
        return None

    def silent_along_in_place(self, x: np.ndarray, step: np.ndarray, ids: np.ndarray, params: dict):
        """:meth:`silent_along` from padded values and steps (V, Dv) and the factors' variables ``ids``
        (F, k), read in place. Default None: no such path."""
        return None


@dataclass(frozen=True, eq=False)
class LinearTemplate(Template):
    """rho = sum_j J_j v_j - b, with constant J_j (d, d_j) and a per-factor target ``params["b"]``."""

    name: str
    kinds: tuple[str, ...]
    J: tuple[np.ndarray, ...]
    linear: bool = field(default=True, init=False)

    @property
    def dims(self) -> tuple[int, ...]:
        return tuple(Jj.shape[1] for Jj in self.J)

    @cached_property
    def J_all(self) -> np.ndarray:
        """The slots' Jacobians side by side, (d, D) (read-only, computed once)."""
        J = np.concatenate(self.J, axis=1)
        J.setflags(write=False)
        return J

    @property
    def dim(self) -> int:
        return self.J[0].shape[0]

    def residual(self, xs, params):
        rho = -np.asarray(params["b"], dtype=np.float64)
        for Jj, xj in zip(self.J, xs, strict=True):
            rho = rho + xj @ Jj.T
        return rho

    def jacobians(self, xs, params):
        F = xs[0].shape[0]
        return [np.broadcast_to(Jj, (F, *Jj.shape)) for Jj in self.J]


@dataclass(frozen=True, eq=False)
class FrozenLinear(Template):
    """A linear factor with its own Jacobian per factor: rho = sum_j J_j[f] v_j - b[f].

    ``params["J0"], params["J1"], ...`` are (F, d, d_j); ``params["b"]`` is (F, d). What a nonlinear
    factor becomes when linearised once and frozen (:meth:`unigbp_bench.graph.Graph.linearised`).
    """

    name: str
    kinds: tuple[str, ...]
    dims: tuple[int, ...]
    dim: int
    linear: bool = field(default=True, init=False)

    def residual(self, xs, params):
        rho = -np.asarray(params["b"], dtype=np.float64)
        for j, xj in enumerate(xs):
            rho = rho + np.einsum("fij,fj->fi", params[f"J{j}"], xj)
        return rho

    def jacobians(self, xs, params):
        return [params[f"J{j}"] for j in range(len(xs))]


def _unary(name: str, kind: str, dim: int) -> LinearTemplate:
    return LinearTemplate(name, (kind,), (np.eye(dim),))


def start(n: int) -> LinearTemplate:
    """Start prior x_0 - start, b = start (n,)."""
    return _unary("start", "x", n)


def dynamics(A_d: np.ndarray, B_d: np.ndarray) -> LinearTemplate:
    """Dynamics x_{k+1} - A_d x_k - B_d u_k on (x_k, u_k, x_{k+1}), b = 0 (paper eq. 18)."""
    n = A_d.shape[0]
    return LinearTemplate("dynamics", ("x", "u", "x"), (-A_d, -B_d, np.eye(n)))


def dynamics_known_input(A_d: np.ndarray) -> LinearTemplate:
    """Dynamics with the input known (clamped): x_{k+1} - A_d x_k - B_d u_k on (x_k, x_{k+1}).

    The known B_d u_k is moved into the target: b = B_d u_k.
    """
    n = A_d.shape[0]
    return LinearTemplate("dynamics_known_input", ("x", "x"), (-A_d, np.eye(n)))


def effort(m: int) -> LinearTemplate:
    """Control effort u_k, b = 0, precision R."""
    return _unary("effort", "u", m)


def tracking(n: int) -> LinearTemplate:
    """Tracking-mode cost x_k - ref_k, b = ref_k, precision Q (k < N) or S (k = N)."""
    return _unary("tracking", "x", n)


def reference_prior(n: int) -> LinearTemplate:
    """Planning-mode prior on the plan r_k - seed_k, b = seed_k."""
    return _unary("reference_prior", "r", n)


def plan_tracking(n: int) -> LinearTemplate:
    """Planning-mode cost x_k - r_k on (x_k, r_k), b = 0, precision Q (k < N) or S (k = N)."""
    return LinearTemplate("plan_tracking", ("x", "r"), (np.eye(n), -np.eye(n)))


def sensor_prior(m_y: int) -> LinearTemplate:
    """Sensor node prior y_k - z_k on y_k (m_y,), b = z_k, precision measurement_cov^-1
    (diag(measurement_std)^-2 in the std form)."""
    return _unary("sensor_prior", "y", m_y)


def measurement(n: int, C: np.ndarray | None = None) -> LinearTemplate:
    """Measurement y_k - C x_k on (y_k, x_k), b = 0, precision sigma_measurement^-2 I (m_y, m_y).

    Parameters
    ----------
    n : int
        State dimension.
    C : ndarray (m_y, n), optional
        The measurement matrix; default the identity (y_k measures the whole state).
    """
    C = np.eye(n) if C is None else np.asarray(C, dtype=np.float64)
    return LinearTemplate("measurement", ("y", "x"), (np.eye(C.shape[0]), -C))


@dataclass(frozen=True, eq=False)
class ConstantVelocity(Template):
    """White-noise-acceleration dynamics x_s' - F(dt) x_s on (x_s, x_s'), x = [p, v] with p, v in R^q.

    ``params["dt"]`` (F,) is each factor's gap (s), ``params["b"]`` (F, 2q) its target (zeros): one batch
    holds every gap of a window. F(dt) = [[I, dt I], [0, I]]; the precision is :func:`cv_precision`.
    """

    q: int = 2
    name: str = field(default="constant_velocity", init=False)
    linear: bool = field(default=True, init=False)

    @property
    def kinds(self):
        return ("x", "x")

    @property
    def dims(self):
        return (2 * self.q, 2 * self.q)

    @property
    def dim(self):
        return 2 * self.q

    def transition(self, dt: np.ndarray) -> np.ndarray:
        """F(dt) for each gap, (F, 2q, 2q)."""
        dt = np.asarray(dt, dtype=np.float64)
        out = np.broadcast_to(np.eye(2 * self.q), (dt.size, 2 * self.q, 2 * self.q)).copy()
        out[:, :self.q, self.q:] = dt[:, None, None] * np.eye(self.q)
        return out

    def residual(self, xs, params):
        Fm = self.transition(params["dt"])
        return xs[1] - np.einsum("fij,fj->fi", Fm, xs[0]) - np.asarray(params["b"], dtype=np.float64)

    def jacobians(self, xs, params):
        Fm = self.transition(params["dt"])
        return [-Fm, np.broadcast_to(np.eye(2 * self.q), Fm.shape)]


def cv_precision(dt, sigma: float, q: int = 2) -> np.ndarray:
    """Precision of :class:`ConstantVelocity` per gap, (F, 2q, 2q): sigma^-2 [[12/dt^3, -6/dt^2],
    [-6/dt^2, 4/dt]] (x) I_q, the inverse of the covariance sigma^2 [[dt^3/3, dt^2/2], [dt^2/2, dt]] (x) I_q
    that white acceleration noise of density sigma^2 builds up over dt seconds."""
    dt = np.atleast_1d(np.asarray(dt, dtype=np.float64))
    blocks = np.stack([np.stack([12 / dt ** 3, -6 / dt ** 2], -1), np.stack([-6 / dt ** 2, 4 / dt], -1)], -2)
    return sigma ** -2 * np.einsum("fab,ij->faibj", blocks, np.eye(q)).reshape(dt.size, 2 * q, 2 * q)


def horizon_prior(n: int) -> LinearTemplate:
    """gbpplanner's horizon prior x_N - h on the window's last state, b = h, precision sigma_horizon^-2 I."""
    return _unary("horizon_prior", "x", n)


@dataclass(frozen=True, eq=False)
class Collision(Template):
    """Inter-robot collision hinge on (x_i,k, x_j,k), paper eq. (24).

    With p the position (the first two state components), d = |p_i - p_j| and r* = ``radius`` (the hinge
    distance d_s: the spec's :meth:`~unigbp_bench.spec.Spec.hinge_distance`):

        h = max(0, 1 - d / r*)
        dh/dp_i = -(p_i - p_j) / (r* d),   dh/dp_j = +(p_i - p_j) / (r* d)   (d < r*)
        dh/dp_i = dh/dp_j = 0                                                (d >= r*)

    and zero on every other component. h depends on the states only through p = p_i - p_j
    (:meth:`coordinates`), and in p its Hessian is d's, negated: d^2 h / dp^2 = -(I - e e^T) / (r* d)
    for d < r*, e = p / d, rank one along the tangent (:meth:`in_coordinates`).
    At d = 0 the direction p_i - p_j is undefined; the
    fallback is the unit vector ``fallback`` (default +x), i.e. the gradient's limit as robot i
    approaches robot j from that side: robot i is pushed along +fallback, robot j along -fallback.
    ``d_eps`` (m) is the distance below which the fallback is used.
    """

    n: int
    radius: float
    fallback: tuple[float, float] = (1.0, 0.0)
    d_eps: float = 1e-12
    name: str = field(default="collision", init=False)
    linear: bool = field(default=False, init=False)
    silent_where_zero: bool = field(default=True, init=False)

    @property
    def kinds(self):
        return ("x", "x")

    @property
    def dims(self):
        return (self.n, self.n)

    @property
    def dim(self):
        return 1

    def coordinates(self):
        return self._P

    @cached_property
    def _P(self):  # p = p_i - p_j: read-only, made once
        P = np.zeros((2, 2 * self.n))
        P[:, :2], P[:, self.n:self.n + 2] = np.eye(2), -np.eye(2)
        P.setflags(write=False)
        return P

    def in_coordinates(self, p, params=None, derivatives=True):
        """h, dh/dp and d^2 h/dp^2 at relative positions p = p_i - p_j (F, 2): see the class docstring."""
        h, J, H = hinge.hinges(np.ascontiguousarray(p, dtype=np.float64), *self.kernel_numbers(), derivatives)
        return (h, J, H) if derivatives else (h, None, None)

    def kernel_numbers(self):
        """The arguments of :mod:`unigbp_bench.hinge`'s kernels: r*, the fallback direction, d_eps, as floats."""
        return float(self.radius), float(self.fallback[0]), float(self.fallback[1]), float(self.d_eps)

    def residual(self, xs, params=None):
        return self.in_coordinates(xs[0][:, :2] - xs[1][:, :2], derivatives=False)[0]

    def jacobians(self, xs, params=None):
        J = self.in_coordinates(xs[0][:, :2] - xs[1][:, :2])[1] @ self.coordinates()  # (F, 1, 2 n)
        return [J[:, :, :self.n], J[:, :, self.n:]]

    def silent_along(self, xs, steps, params=None):
        """Out of contact all along the step: d(alpha) >= d(0) - alpha |s_i - s_j| (the triangle
        inequality, s the steps' positions) stays at least r* up to alpha = 1."""
        def dist(v):
            diff = v[0][:, :2] - v[1][:, :2]
            return np.sqrt(np.einsum("fi,fi->f", diff, diff))
        return dist(xs) - dist(steps) >= self.radius

    def rows_in_place(self, point, ids, W, params=None):
        """The rows of the hinges in contact, by :func:`unigbp_bench.hinge.hinge_rows` (W: the hinge's 1 x 1
        precision)."""
        live, A, c = hinge.hinge_rows(*_c(point, ids), self.n, float(np.sqrt(W[0, 0])), *self.kernel_numbers())
        return A, c, live

    def silent_along_in_place(self, x, step, ids, params=None):
        """:meth:`silent_along` by :func:`unigbp_bench.hinge.hinges_silent_along`."""
        return hinge.hinges_silent_along(*_c(x, step, ids), float(self.radius))


def _c(*arrays):
    """The arrays C-contiguous (what a compiled kernel takes: one signature)."""
    return [np.ascontiguousarray(a) for a in arrays]


def min_pair_distance(positions: np.ndarray) -> tuple[float, np.ndarray]:
    """Smallest inter-robot distance.

    Parameters
    ----------
    positions : ndarray, shape (robots, steps, 2)

    Returns
    -------
    dmin : float
        The smallest distance over all pairs and steps (inf for one robot).
    per_step : ndarray, shape (steps,)
        The smallest pair distance at each step.
    """
    R = positions.shape[0]
    if R < 2:
        return float("inf"), np.full(positions.shape[1], np.inf)
    i, j = np.triu_indices(R, 1)
    d = np.linalg.norm(positions[i] - positions[j], axis=-1)  # (pairs, steps)
    per_step = d.min(axis=0)
    return float(per_step.min()), per_step
