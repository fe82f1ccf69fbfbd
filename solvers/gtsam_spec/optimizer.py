"""Solving one compiled window: :func:`optimize`, the backtracking Gauss-Newton loop, its energy and its
result.

Which optimiser runs when:

* **No collision factors** (a linear graph): GTSAM's ``GaussNewtonOptimizer`` with ``GaussNewtonParams``
  (one iteration: every factor is linear, one step is exact; multifrontal Cholesky, or multifrontal QR
  when a precision exceeds ``QR_ABOVE`` or Cholesky refuses). GTSAM's own optimizer rather than a bare
  ``linearize().optimize()`` step, for GTSAM's optimizer is the reference.
* **Collision hinges, ``method="gauss-newton"`` (the default)**: a hand-written Gauss-Newton loop with
  backtracking (:func:`gauss_newton`). ``GaussNewtonOptimizer`` takes full steps, and on the hinges (as
  ``CustomFactor``) it cycles between hinge active sets and does not settle (on exp2: tested); the loop
  halves a step until the energy does not grow (Gauss-Newton's rule, the same as GBP's line search).
  Each iteration the linear factors are GTSAM's own linearisation (made once: they are linear) and the
  hinges are linearised in NumPy, all pairs at once; only the *active* hinges (d < r*) become
  ``JacobianFactor`` rows (an inactive one has zero residual and zero Jacobian), so the Python work per
  iteration is one call per active hinge and no Python callback runs inside GTSAM. The energy of a
  trial step (:class:`Energy`) is 0.5 |A x - b|^2 (A, b: GTSAM's whitened sparse Jacobian of the linear
  factors) plus the hinges'.
* **``method="lm"``**: GTSAM's ``LevenbergMarquardtOptimizer`` on the ``NonlinearFactorGraph`` of the
  native factors plus one :func:`~unigbp_bench.solvers.gtsam_spec.native.hinge_factor` per pair (Python
  callbacks: slower, an independent check).

Gauss-Newton converges linearly where hinges are active (their curvature is not in its model).
"""

from __future__ import annotations

from dataclasses import dataclass

import gtsam
import numpy as np
import scipy.sparse

from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers.gtsam_backend import QR_ABOVE, backtrack, optimize_linear, refusal
from unigbp_bench.solvers.gtsam_spec.compiler import SpecFactorGraph
from unigbp_bench.solvers.gtsam_spec.native import hinge, hinge_factor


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
    raise refusal("solve the linear system", error)


def sparse_rows(sg: SpecFactorGraph, gfg: gtsam.GaussianFactorGraph, csr: bool = True) -> tuple:
    """GTSAM's whitened sparse Jacobian of ``gfg`` as (A (rows, D) with columns in ``sg.order``, b); A is
    a CSR matrix, or (``csr=False``) triplets that only multiply (no conversion to build: for rows that
    change every window)."""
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


class Energy:
    """The window's energy at stacked values x (in ``sg.order``): GTSAM's whitened linear rows plus the
    hinges, 0.5 |A x - b|^2 + 0.5 sum_p h_p(x)^2 / sigma_collision^2.

    Parameters
    ----------
    sg : SpecFactorGraph
        The compiled window (its hinge pairs, radius and sigma).
    *graphs : gtsam.GaussianFactorGraph
        Soft linear factor graphs whose whitened rows are part of the energy.
    rows : sequence of (A, b)
        Precomputed rows (:func:`sparse_rows`), added to those of ``graphs``.
    csr : bool
        Whether the rows of ``graphs`` are kept as a CSR matrix (else as triplets).
    """

    def __init__(self, sg: SpecFactorGraph, *graphs: gtsam.GaussianFactorGraph, rows=(), csr: bool = True):
        self.parts = [*rows, *(sparse_rows(sg, g, csr) for g in graphs)]
        self.ii, self.jj = sg.state_index(sg.hinge_keys[:, 0]), sg.state_index(sg.hinge_keys[:, 1])
        self.keys_i, self.keys_j = sg.hinge_keys[:, 0], sg.hinge_keys[:, 1]
        self.radius, self.w = sg.radius, sg.sigma_collision ** -2

    def hinges(self, x):
        """:func:`~unigbp_bench.solvers.gtsam_spec.native.hinge` of every pair at x: (h, dh/dp_i)."""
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


def _hinge_rows(sg: SpecFactorGraph, energy: Energy, x: np.ndarray) -> list:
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
class Result:
    """What an optimiser returns: the stacked answer ``flat`` (in ``sg.order``), its iterations, whether it
    converged, the last step's largest change, the change of every iteration (``history``), and
    ``linear_at`` (x -> the graph linearised at x, for the marginals; None: the graph is linear)."""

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


def gauss_newton(sg: SpecFactorGraph, lin: gtsam.GaussianFactorGraph, energy: Energy, x: np.ndarray,
                 settings: GTSAMSettings, qr: bool, project_first: bool, reduced=None) -> Result:
    """The backtracking Gauss-Newton loop of the module docstring, from stacked values ``x``: each
    iteration solves ``lin`` (the linear factors, linear about 0) with the active hinges linearised at x
    (GTSAM's elimination), then halves the step until ``energy`` does not grow. ``project_first`` takes
    the first step whole (hard dynamics: it projects onto the constraints, which are not in the soft
    energy).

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
    return Result(x, iterations, converged, change, history, linear_at)


def soft_factors(lin: gtsam.GaussianFactorGraph, hard) -> gtsam.GaussianFactorGraph:
    """The soft factors of ``lin`` (those whose index is not in ``hard``): the part of it in the energy."""
    soft = gtsam.GaussianFactorGraph()
    hard = set(hard)
    for f in range(lin.size()):
        if f not in hard:
            soft.push_back(lin.at(f))
    return soft


def optimize(sg: SpecFactorGraph, settings: GTSAMSettings, initial: np.ndarray | None = None) -> Result:
    """Solve the compiled window (see the module docstring for which optimiser runs when), from
    ``initial`` (stacked in ``sg.order``; default ``sg.initial``)."""
    qr = sg.max_precision > QR_ABOVE
    start = sg.initial if initial is None else sg.values(initial)
    if not len(sg.hinge_keys):
        vals = _gauss_newton_linear(sg, qr, start)
        return Result(sg.flat(vals), 1, True, 0.0, [])
    lin = sg.graph.linearize(sg.zero())  # every factor of sg.graph is linear: exact
    energy = Energy(sg, soft_factors(lin, sg.hard))
    x = sg.flat(start)
    if settings.method != "lm":
        return gauss_newton(sg, lin, energy, x, settings, qr, project_first=bool(sg.hard))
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
        raise refusal("optimise the graph", e) from None

    def linear_at(x):
        return _with(lin, _hinge_rows(sg, energy, x))

    step = sg.flat(optimize_linear(linear_at(x), qr)) - x
    change = float(np.max(np.abs(step)))
    return Result(x, opt.iterations(), change < settings.tol, change, [], linear_at)
