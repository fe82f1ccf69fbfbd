"""GTSAM on the graph IR (solver ``"gtsam-ir"``), and the GTSAM helpers both compilations share.

The reference, solver ``"gtsam"``, is the *independent* compilation of :mod:`unigbp_bench.solvers.gtsam_spec`
(the spec straight into GTSAM's own factors, no code shared with the IR or its templates);
:func:`unigbp_bench.solvers.gtsam_spec.solve_gtsam` takes it for a graph compiled by ``compile_spec``, given
the spec it was compiled from (the graph does not point back at it), and this module's path for a graph
without a spec window (hand-built, or changed by a study: ``Graph.linearised``), whose ``Solution.solver``
then says ``"gtsam-ir"``.

``solve_gtsam_ir`` (solver ``"gtsam-ir"``) is the IR path, a fast linear-algebra cross-check of the
GBP engine on the *same* graph (it reproduces a bug of a template, so it is not the reference):

* A linear factor rho = sum_j J_j v_j - b with precision W becomes a ``JacobianFactor`` whitened by
  hand: W = U^T U (U upper, Cholesky), rows U J_j and right-hand side U b, unit noise. With
  ``hard_dynamics`` the dynamics factors keep J_j and b unwhitened under
  ``noiseModel.Constrained.All(n)`` (exact equality constraints).
* A nonlinear factor (the collision hinge) becomes a ``CustomFactor`` whose error and Jacobians are
  the template's own (``unigbp_bench.factors``), with ``noiseModel.Gaussian.Information(W)``.
* A purely linear graph is a ``GaussianFactorGraph`` solved once (sparse multifrontal Cholesky; QR,
  ``EliminateQR``, when a precision exceeds ``QR_ABOVE`` or Cholesky refuses).
  With nonlinear factors the linear ones are wrapped in ``LinearContainerFactor`` (linearised
  about 0) and the ``NonlinearFactorGraph`` is solved by Gauss-Newton,
  ``values.retract(graph.linearize(values).optimize())``, a loop of our own rather than GTSAM's
  optimizers, so that each step linearises the Python ``CustomFactor`` callbacks once and the step
  rule is ours: a backtracking line search on ``graph.error`` (a full step can cycle between two
  hinge active sets), or by ``LevenbergMarquardtOptimizer``.

GTSAM keys are the IR variable ids. ``gtsam.Marginals`` (Cholesky) gives the covariances; where a
precision exceeds ``QR_ABOVE`` or Cholesky refuses, the graph linearised at the solution is eliminated
into a Bayes tree by QR and each marginal is read from its square-root factor R (cov = R^-1 R^-T),
:func:`qr_marginals`.

The helpers the independent compilation uses too: :data:`QR_ABOVE`, :class:`SolverError` and
:func:`refusal`, :func:`optimize_linear`, :func:`backtrack` (Gauss-Newton's step rule),
:func:`marginal_covariances` and :func:`initial_values`.
"""

from __future__ import annotations

import time

import gtsam
import numpy as np
import scipy.linalg

from unigbp_bench.graph import Covariances, Graph, Solution, whitened_rows
from unigbp_bench.settings import GTSAMSettings

#: Graphs with a factor precision above this are eliminated by QR (GTSAM's ``EliminateQR``): its
#: default Cholesky squares the condition number and refuses (or loses) the soft directions next to
#: sigma_dynamics <= 1e-4 ("Indeterminate linear system").
QR_ABOVE = 1e8


class SolverError(RuntimeError):
    """GTSAM refused the problem (e.g. an indeterminate or too ill-conditioned system); one line."""


HARD_TEMPLATES = ("dynamics", "dynamics_known_input")


def _jacobian_factor(keys, blocks, b, model):
    args = []
    for k, A in zip(keys, blocks, strict=True):
        args += [int(k), np.ascontiguousarray(A)]
    if len(keys) > 3:
        raise ValueError(f"GTSAM JacobianFactor takes at most 3 keys, got {len(keys)}")
    return gtsam.JacobianFactor(*args, np.ascontiguousarray(b), model)


def linear_factors(graph: Graph, hard_dynamics: bool = False) -> list:
    """JacobianFactors for every linear factor of ``graph`` (one Python loop over factors: GTSAM's API)."""
    out = []
    for batch in graph.batches:
        t = batch.template
        if not t.linear:
            continue
        d = t.dim
        hard = hard_dynamics and t.name in HARD_TEMPLATES
        b_all = np.asarray(batch.params["b"], dtype=np.float64)
        F = len(batch)
        Js = t.jacobians([np.zeros((F, dj)) for dj in t.dims], batch.params)  # each (F, d, d_j)
        if hard:
            model = gtsam.noiseModel.Constrained.All(d)
            for f in range(F):
                out.append(_jacobian_factor(batch.var_ids[f], [J[f] for J in Js], b_all[f], model))
            continue
        A, Ub = whitened_rows(graph, batch, graph.init)  # W = U^T U: rows U J_j, right-hand side U b
        unit = gtsam.noiseModel.Unit.Create(d)
        offs = np.concatenate([[0], np.cumsum(t.dims)])
        UJ = [A[:, :, offs[j]:offs[j + 1]] for j in range(t.arity)]
        for f in range(F):
            out.append(_jacobian_factor(batch.var_ids[f], [Aj[f] for Aj in UJ], Ub[f], unit))
    return out


def _custom_factors(graph: Graph) -> list:
    out = []
    for batch in graph.batches:
        t = batch.template
        if t.linear:
            continue
        for f in range(len(batch)):
            params = {k: np.asarray(v)[f:f + 1] for k, v in batch.params.items()}

            def error(this, values, H, t=t, params=params):
                xs = [values.atVector(k)[None, :] for k in this.keys()]
                if H is not None:
                    for j, Jj in enumerate(t.jacobians(xs, params)):
                        H[j] = Jj[0]
                return t.residual(xs, params)[0]

            model = gtsam.noiseModel.Gaussian.Information(np.ascontiguousarray(batch.W[f]))
            out.append(gtsam.CustomFactor(model, [int(k) for k in batch.var_ids[f]], error))
    return out


def _filled(container, graph: Graph, flat: np.ndarray):
    """A gtsam Values / VectorValues holding each variable's block of the stacked vector."""
    o = graph.offsets
    for v in range(graph.n_variables):
        container.insert(v, np.ascontiguousarray(flat[o[v]:o[v + 1]]))
    return container


def refusal(what: str, e: Exception) -> SolverError:
    """The one-line :class:`SolverError` for GTSAM refusing to ``what`` (its first words quoted)."""
    first = " ".join(str(e).split())[:160]
    return SolverError(f"GTSAM could not {what} ({first}); the precisions may be too far apart (sigmas below "
                       "~1e-6 next to unit weights), or a variable is undetermined")


def optimize_linear(gfg, qr: bool = False, ordering=None):
    """Solve a GaussianFactorGraph: multifrontal Cholesky, or QR when ``qr`` or Cholesky refuses. With
    a ``gtsam.Ordering`` (every key of ``gfg``), sequential elimination in that order instead."""
    def solve(*function):
        if ordering is None:
            return gfg.optimize(*function)
        return gfg.eliminateSequential(ordering, *function).optimize()

    try:
        if not qr:
            try:
                return solve()
            except RuntimeError:
                pass  # Cholesky refused: QR below
        return solve(gtsam.EliminateQR)
    except RuntimeError as e:
        raise refusal("solve the linear system", e) from None


def backtrack(trial_at, energy, e0: float, full: bool = False):
    """Gauss-Newton's backtracking rule: halve alpha from 1 until ``energy(trial_at(alpha)) <= e0``, or
    alpha < 1e-3 (then that smallest step is taken), or at once when ``full``. Returns
    (alpha, the trial point, its energy)."""
    alpha = 1.0
    while True:
        trial = trial_at(alpha)
        e = energy(trial)
        if e <= e0 or alpha < 1e-3 or full:
            return alpha, trial, e
        alpha *= 0.5


def qr_marginals(gfg, keys) -> list:
    """Marginal covariances of the variables ``keys`` (a list of GTSAM keys, or an int V for the keys
    0..V-1) of a linear graph, by QR only.

    The graph is eliminated into a Bayes tree with ``EliminateQR``; each variable's marginal is the
    Bayes tree's ``marginalFactor`` (QR again), a conditional with upper-triangular R and unit noise,
    so cov = R^-1 R^-T without forming or factorising an information matrix (which squares the
    condition number: GTSAM's ``Marginals`` refuses stiff graphs such as sigma_dynamics = 1e-5 next
    to unit weights).
    """
    keys = range(keys) if isinstance(keys, int) else keys
    bt = gfg.eliminateMultifrontal(gtsam.Ordering.OrderingType.COLAMD, gtsam.EliminateQR)
    covs = []
    for v in keys:
        cond = bt.marginalFactor(v, gtsam.EliminateQR)
        if not isinstance(cond.get_model(), gtsam.noiseModel.Unit):
            raise RuntimeError(f"the marginal of variable {v} is not a unit-noise square root")
        R = np.asarray(cond.R())
        R_inv = scipy.linalg.solve_triangular(R, np.eye(R.shape[0]))
        covs.append(R_inv @ R_inv.T)
    return covs


def marginal_covariances(gfg, solution, keys, qr: bool) -> list:
    """Covariances (a list of (d, d) arrays) of the variables ``keys`` of the linear graph ``gfg`` (at
    ``solution``, VectorValues or Values): ``gtsam.Marginals`` unless ``qr`` or it refuses, then
    :func:`qr_marginals`."""
    if not qr:
        try:
            m = gtsam.Marginals(gfg, solution)
            return [np.array(m.marginalCovariance(v)) for v in keys]
        except RuntimeError:
            pass  # Cholesky refused: QR below
    try:
        return qr_marginals(gfg, list(keys))
    except RuntimeError as e:
        first = " ".join(str(e).split())[:160]
        raise SolverError(f"GTSAM could not compute the marginal covariances ({first}); solve without "
                          "covariances, or with GBP") from None


def _marginals(gfg, solution, n_variables: int, qr: bool) -> Covariances:
    """:func:`marginal_covariances` of the IR's variables 0..V-1."""
    return Covariances.from_list(marginal_covariances(gfg, solution, range(n_variables), qr))


def _flat(graph: Graph, get) -> np.ndarray:
    return np.concatenate([np.asarray(get(v), dtype=np.float64).ravel() for v in range(graph.n_variables)])


def initial_values(graph: Graph, initial) -> np.ndarray:
    """``initial`` checked as a start for ``graph`` (a finite (total_dim,) vector); None: ``graph.init``."""
    if initial is None:
        return graph.init
    x = np.asarray(initial, dtype=np.float64)
    D = int(graph.offsets[-1])
    if x.shape != (D,) or not np.all(np.isfinite(x)):
        raise ValueError(f"initial: a finite vector of the graph's {D} values expected, got shape {x.shape}")
    return x


def solve_gtsam_ir(graph: Graph, settings: GTSAMSettings | None = None, *, covariances: bool = True,
                   initial=None, **overrides) -> Solution:
    """Solve the IR itself with GTSAM (the cross-check that shares the templates; solver ``"gtsam-ir"``).

    Parameters
    ----------
    graph : Graph
    settings : GTSAMSettings, optional
        Method, iterations, tolerance, hard dynamics (default ``GTSAMSettings()``); keywords
        override single fields (e.g. ``hard_dynamics=True``, ``method="lm"``).
    covariances : bool
        Marginal covariances of every variable (``gtsam.Marginals``, or QR: :func:`qr_marginals`).
    initial : ndarray (total_dim,), optional
        Where Gauss-Newton / Levenberg-Marquardt start (default ``graph.init``); a linear graph is
        solved once, from no start.

    Returns
    -------
    Solution
        ``iterations`` is 1 for a linear graph (one exact solve); ``phases`` has ``build``,
        ``optimize`` and ``unpack`` seconds.
    """
    s = (settings or GTSAMSettings()).replace(**overrides)
    start = initial_values(graph, initial)
    t0 = time.perf_counter()
    lin = linear_factors(graph, s.hard_dynamics)
    custom = _custom_factors(graph)
    stiff = max((float(np.max(b.W)) for b in graph.batches if len(b)), default=0.0)
    qr = stiff > QR_ABOVE
    history = []
    if not custom:
        gfg = gtsam.GaussianFactorGraph()
        for jf in lin:
            gfg.add(jf)
        t_build = time.perf_counter()
        vv = optimize_linear(gfg, qr)
        t_opt = time.perf_counter()
        values = _flat(graph, vv.at)
        iterations, converged, change = 1, True, 0.0
        marg = (lambda: _marginals(gfg, vv, graph.n_variables, qr)) if covariances else None
    else:
        zero = _filled(gtsam.Values(), graph, np.zeros(graph.offsets[-1]))
        nfg = gtsam.NonlinearFactorGraph()
        for jf in lin:
            nfg.add(gtsam.LinearContainerFactor(jf, zero))
        for cf in custom:
            nfg.add(cf)
        vals = _filled(gtsam.Values(), graph, start)
        t_build = time.perf_counter()
        converged, change, iterations = False, np.inf, 0
        if s.method == "lm":
            params = gtsam.LevenbergMarquardtParams()
            params.setMaxIterations(s.max_iters)
            params.setRelativeErrorTol(0.0)
            params.setAbsoluteErrorTol(0.0)
            params.setErrorTol(0.0)
            opt = gtsam.LevenbergMarquardtOptimizer(nfg, vals, params)
            vals = opt.optimize()
            iterations = opt.iterations()
            delta = optimize_linear(nfg.linearize(vals), qr)
            change = float(np.max(np.abs(_flat(graph, delta.at))))
            converged = change < s.tol
        else:
            energy = nfg.error(vals)
            for it in range(1, s.max_iters + 1):
                iterations = it
                delta = optimize_linear(nfg.linearize(vals), qr)
                step = _flat(graph, delta.at)
                # backtracking on the true energy: a full step can cycle between hinge active sets
                alpha, vals, energy = backtrack(
                    lambda a, vals=vals, step=step: vals.retract(_filled(gtsam.VectorValues(), graph, a * step)),
                    nfg.error, energy)
                change = float(np.max(np.abs(alpha * step)))
                history.append(change)
                if change < s.tol:
                    converged = True
                    break
        t_opt = time.perf_counter()
        values = _flat(graph, vals.atVector)
        marg = (lambda: _marginals(nfg.linearize(vals), vals, graph.n_variables, qr)) if covariances else None
    cov = None if marg is None else marg()
    t_end = time.perf_counter()
    return Solution(graph=graph, values=values, cov=cov, iterations=iterations, converged=converged,
                    final_change=change, seconds=t_end - t0,
                    solver="gtsam-ir" + ("-hard" if s.hard_dynamics else ""), history=history,
                    phases={"build": t_build - t0, "optimize": t_opt - t_build, "unpack": t_end - t_opt})
