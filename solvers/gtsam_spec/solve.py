"""The entry points: one window of a spec solved by the independent compilation, the answer on the IR
graph's variables (:func:`solve_spec_gtsam`, :func:`solve_window`, :func:`has_window`), and the GTSAM
reference for any graph (:func:`solve_gtsam`: this compilation, or the IR path for a graph without a window).

Owns the choice between a kept :class:`~unigbp_bench.solvers.gtsam_spec.WindowCache` (collision hinges,
``method="gauss-newton"``) and a fresh :func:`~unigbp_bench.solvers.gtsam_spec.compile_window` with
:func:`~unigbp_bench.solvers.gtsam_spec.optimize`, the mapping of a start and of the answer between the
IR's layout and the stacked keys (matched by (robot, kind, step)), and the covariances: GTSAM's marginals
of the graph linearised at the solution
(:func:`unigbp_bench.solvers.gtsam_backend.marginal_covariances`: ``gtsam.Marginals``, or QR for stiff
graphs).
"""

from __future__ import annotations

import time

import numpy as np

from unigbp_bench.graph import Covariances, Graph, Solution
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers.gtsam_backend import QR_ABOVE, initial_values, marginal_covariances, solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec.cache import MOVING, window_cache
from unigbp_bench.solvers.gtsam_spec.compiler import compile_window
from unigbp_bench.solvers.gtsam_spec.optimizer import optimize
from unigbp_bench.spec import Spec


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
        the same structure (:class:`~unigbp_bench.solvers.gtsam_spec.WindowCache`,
        :func:`~unigbp_bench.solvers.gtsam_spec.window_cache`; the same linear systems as a fresh
        :func:`~unigbp_bench.solvers.gtsam_spec.compile_window`). False builds everything for this call
        (what ``bench`` times).
    **window
        The window arguments of ``compile_window`` (those of ``compile_spec``); settings fields
        (e.g. ``hard_dynamics=True``) are accepted here too.

    Returns
    -------
    Solution
        ``solver`` is ``"gtsam"`` (``"gtsam-hard"`` with hard dynamics); ``phases`` has ``build`` (the
        compilation from the spec: with a kept ``WindowCache`` only the window's own factors),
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
        own = None if wc.fresh else {k: window.get(k) for k in MOVING}  # fresh: built for this window
        wc.fresh = False
        run = lambda x0: wc.solve(s, x0, own)  # noqa: E731
    else:
        sg = compile_window(spec, hard_dynamics=s.hard_dynamics, **window)
        positions = sg.ir_positions
        run = lambda x0: optimize(sg, s, x0)  # noqa: E731
    pos = positions(graph)
    idx = sg.ir_index(pos)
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
    ``cache`` keeps what does not move between windows of one structure
    (:class:`~unigbp_bench.solvers.gtsam_spec.WindowCache`): a receding window retargeted in place
    (:func:`unigbp_bench.graph.retarget`) is compiled once and each later window adds only its start and
    reference priors.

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


def solve_gtsam(graph: Graph, settings: GTSAMSettings | None = None, *, spec: Spec | None = None,
                covariances: bool = True, initial=None, **overrides) -> Solution:
    """The GTSAM reference: the independent compilation of ``spec`` and the graph's window
    (:func:`solve_window`, ``Solution.solver == "gtsam"``) when ``graph`` came from
    ``compile_spec(spec, ...)``; else (a hand-built or frozen graph)
    :func:`unigbp_bench.solvers.gtsam_backend.solve_gtsam_ir`, ``Solution.solver == "gtsam-ir"``. Same
    parameters as ``solve_gtsam_ir``.

    Raises
    ------
    ValueError
        For a compiled graph without its ``spec``: the independent compilation needs it, and the IR
        path is not independent, so it is not taken in its place (ask ``solve_gtsam_ir`` for that).
    """
    if has_window(graph):
        if spec is None:
            raise ValueError("this graph was compiled from a spec: pass spec= (the spec it was compiled from) for "
                             "the independent GTSAM compilation, or solve its IR with solve_gtsam_ir (gtsam-ir)")
        return solve_window(graph, settings, spec=spec, covariances=covariances, initial=initial, **overrides)
    return solve_gtsam_ir(graph, settings, covariances=covariances, initial=initial, **overrides)
