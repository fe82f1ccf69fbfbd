"""The Python API the CLI is a thin layer over.

>>> import unigbp_bench as ub
>>> sol = ub.solve("exp3", solver="gbp")        # spec name, path, Spec or Graph
>>> sol.converged, sol.min_distance()            # doctest: +SKIP
>>> ub.api.write_npz(sol, "exp3.npz")           # x, u, r, cov_x, iterations, converged
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unigbp_bench.graph import Graph, Solution, compile_spec
from unigbp_bench.io import atomic_savez, printable
from unigbp_bench.settings import CommsSettings, GBPSettings, GTSAMSettings
from unigbp_bench.spec import Spec, load_spec

SOLVERS = ("gbp", "gtsam", "gtsam-ir")


def as_problem(problem, spec: Spec | None = None) -> tuple[Graph, Spec | None]:
    """(graph, spec) from a Graph (with the ``spec`` it was compiled from, if any), a Spec, or a spec path /
    shipped name (compiled with :func:`compile_spec`)."""
    if isinstance(problem, Graph):
        if spec is not None and not isinstance(spec, Spec):
            raise TypeError(f"spec= expects a Spec, got {type(spec).__name__}")
        return problem, spec
    if spec is not None:
        raise ValueError("spec= goes with a Graph; a spec or a spec path is its own spec")
    if isinstance(problem, str | Path):
        problem = load_spec(problem)
    if isinstance(problem, Spec):
        return compile_spec(problem), problem
    raise TypeError(f"expected a Graph, a Spec or a spec path, got {type(problem).__name__}")


def as_graph(problem) -> Graph:
    """A Graph from a Graph, a Spec, or a spec path / shipped name."""
    return as_problem(problem)[0]


def solve(problem, solver: str = "gbp", *, spec: Spec | None = None, covariances: bool = True, settings=None,
          initial=None, distributed: bool = False, comms: CommsSettings | None = None, **options) -> Solution:
    """Solve one planning window with GBP or GTSAM: the MAP of the graph's energy.

    ``"gtsam"`` is the independent reference: the spec and the graph's window compiled again, straight into
    GTSAM's own factors (:mod:`unigbp_bench.solvers.gtsam_spec`), the answer returned on ``graph``'s
    variables. The graph never points back at its spec, so give the spec: as ``problem`` (a spec or a spec
    file, compiled here), or beside a compiled graph as ``spec=``; a compiled graph without it is refused
    (ValueError), rather than quietly solved by the IR path, which is not independent. A graph without a
    spec window (built by hand, or changed by a study, e.g. ``Graph.linearised``) has nothing to compile
    again: it is solved on its IR and ``Solution.solver`` says ``"gtsam-ir"``. ``"gtsam-ir"`` always
    solves the IR itself (the same templates as GBP: a fast linear-algebra cross-check, not an
    independent one).

    The graph's variables, factors and energy are defined in docs/model.md, sections 2-3. GBP
    passes messages until its verdict (the means settle and the energy's gradient vanishes); GTSAM
    solves the linear system once (linear graphs) or by Gauss-Newton (with collision factors). On
    linear graphs both reach the same MAP; with collision factors, the same local minimum only where
    both find it (compare their energies).

    Parameters
    ----------
    problem : Graph, Spec, str or Path
        A graph (``compile_spec`` or built by hand), a validated spec, or a spec file path / the name
        of a shipped spec (``"exp1"``).
    spec : Spec, optional
        With a graph ``problem``: the spec it was compiled from, whose ``[solver]`` table GBP starts from,
        whose ``[comms]`` table a distributed solve uses and which ``"gtsam"`` compiles again
        (``Solution.spec``).
    solver : {"gbp", "gtsam", "gtsam-ir"}
        The backend.
    covariances : bool
        Compute the marginal covariance of every variable (``Solution.cov``).
    settings : GBPSettings or GTSAMSettings, optional
        Start from these instead of the spec's ``[solver]`` table (GBP) or the defaults.
    initial : ndarray (total_dim,), optional
        GTSAM only: where Gauss-Newton starts, in the graph's layout (``graph.offsets``), e.g. the
        previous receding window's solution moved one step (:func:`~unigbp_bench.graph.shift_values`);
        default the graph's initial values (the spec's seed). Only the path to the answer changes: a
        start near it saves iterations with collision factors; a linear graph is one exact step from
        anywhere. (GBP starts from its messages: ``GBP.warm_start`` / ``GBP.advance``.)
    distributed : bool
        GBP run by the robots (:mod:`unigbp_bench.solvers.distributed`): each robot its own chain, the
        messages between robots over the network ``comms``; ``Solution.comms`` holds the message and
        byte counters per robot, ``Solution.iterations`` counts outer steps. Needs ``solver="gbp"``
        and the robots schedule (``schedule`` None, ``"robots"`` or ``"sweep"``).
    comms : CommsSettings, optional
        With ``distributed``: the network (default the spec's ``[comms]`` table, else no faults).
    **options
        Fields of :class:`~unigbp_bench.settings.GBPSettings` (``schedule``, ``max_iters``, ``tol``,
        ``damping``, ``relinearise_every``, ``relin_step``, ``newton``, ``line_search``, ``residual_tol``) or of
        :class:`~unigbp_bench.settings.GTSAMSettings` (``method``, ``max_iters``, ``tol``,
        ``hard_dynamics``); None leaves a field as it is. Caller options win over the spec's.

    Returns
    -------
    Solution
        ``values`` (total_dim,), ``cov`` (a (d, d) array per variable, or None), ``iterations``,
        ``converged``, ``final_change``, ``residual``, ``seconds`` (wall time, s), ``phases``, ``solver``.

    Raises
    ------
    SpecError
        When ``problem`` names a spec file that is missing or malformed.
    unigbp_bench.solvers.GBPDivergence
        When GBP produces non-finite numbers, an indefinite belief or a growing change.
    ValueError
        For an unknown ``solver`` or option value; TypeError for an option the solver does not have.

    Examples
    --------
    >>> import unigbp_bench as ub
    >>> gbp = ub.solve("exp1", solver="gbp")
    >>> ref = ub.solve("exp1", solver="gtsam")
    >>> bool(abs(gbp.values - ref.values).max() < 1e-8)
    True
    >>> gbp.value(0, "u", 0).shape                    # robot 0's first input [ax, ay] (m/s²)
    (2,)
    """
    graph, spec = as_problem(problem, spec)
    sol = _solve(graph, spec, solver, covariances, settings, initial, distributed, comms, options)
    sol.spec = spec
    return sol


def _solve(graph: Graph, spec: Spec | None, solver: str, covariances: bool, settings, initial, distributed: bool,
           comms, options: dict) -> Solution:
    """:func:`solve` on a graph and its spec (None: a graph alone)."""
    if distributed:
        return _solve_distributed(graph, spec, solver, covariances, settings, initial, comms, options)
    if comms is not None:
        raise ValueError("comms= is for distributed=True")
    if solver == "gbp":
        from unigbp_bench.solvers.gbp import solve_gbp

        if initial is not None:
            raise ValueError("initial= is for the GTSAM solvers; GBP warm-starts from an engine's messages "
                             "(GBP.warm_start, GBP.advance)")
        base = settings or (spec.solver if spec is not None else GBPSettings())
        return solve_gbp(graph, base.replace(**options), covariances=covariances)
    if solver in ("gtsam", "gtsam-ir"):
        from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
        from unigbp_bench.solvers.gtsam_spec import solve_gtsam

        gtsam_settings = (settings or GTSAMSettings()).replace(**options)
        if solver == "gtsam":
            return solve_gtsam(graph, gtsam_settings, spec=spec, covariances=covariances, initial=initial)
        return solve_gtsam_ir(graph, gtsam_settings, covariances=covariances, initial=initial)
    raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


def _solve_distributed(graph: Graph, spec: Spec | None, solver: str, covariances: bool, settings, initial, comms,
                       options: dict) -> Solution:
    """``solve(..., distributed=True)``: the robots schedule over the network ``comms``."""
    from unigbp_bench.solvers.distributed import solve_distributed

    if solver != "gbp" or initial is not None or options.get("hard_dynamics") or \
            options.pop("schedule", None) not in (None, "robots", "sweep"):
        raise ValueError("distributed=True runs GBP's robots schedule (solver=\"gbp\"; no initial=, "
                         "hard_dynamics or another schedule)")
    options.pop("hard_dynamics", None)
    base = settings or (spec.solver if spec is not None else GBPSettings())
    comms = comms or (spec.comms if spec is not None else CommsSettings())
    sol, report = solve_distributed(graph, base.replace(**options), comms, covariances=covariances)
    sol.comms = report
    return sol


def covariances_exact(sol: Solution) -> bool:
    """Whether ``sol.cov`` are the exact marginals of its (linearised) graph: GTSAM's always are, and so
    are GBP's with the ``cluster`` schedule (a junction tree of the time chain); with the other schedules
    only on a tree. On a loopy graph those variances are approximate, typically overconfident."""
    return not sol.solver.startswith("gbp") or sol.solver == "gbp-cluster" or sol.graph.is_tree()


def write_npz(sol: Solution, path, **extra) -> Path:
    """Write ``x``, ``u``, ``r`` (planning mode), ``cov_x``, ``cov_exact`` (False: GBP on a loopy graph,
    approximate covariances), ``iterations``, ``converged`` and the solver's name, seconds and final
    change, atomically; a distributed solve's counters
    (:func:`~unigbp_bench.solvers.distributed.npz_arrays`) and ``extra`` arrays beside them."""
    arrays = dict(sol.trajectories())
    if sol.comms is not None:
        from unigbp_bench.solvers.distributed import npz_arrays

        extra = {**npz_arrays(sol.comms), **extra}
    if sol.cov is not None:
        arrays["cov_exact"] = np.bool_(covariances_exact(sol))
    arrays.update(iterations=np.int64(sol.iterations), converged=np.bool_(sol.converged),
                  final_change=np.float64(sol.final_change), seconds=np.float64(sol.seconds),
                  solver=np.str_(sol.solver), min_distance=np.float64(sol.min_distance()))
    arrays.update(extra)
    return atomic_savez(path, **arrays)


def summary(sol: Solution) -> str:
    """The one-paragraph summary ``unigbp-bench solve`` prints (with a distributed solve's counters)."""
    spec = sol.spec
    name = printable(spec.name) if spec is not None else "graph"
    lines = [f"{name}: {sol.solver}, {sol.graph.n_variables} variables, {sol.graph.n_factors} factors",
             f"  iterations      {sol.iterations}",
             f"  converged       {'yes' if sol.converged else 'NO'}",
             f"  final change    {sol.final_change:.3g}",
             f"  residual        {sol.residual:.3g} (first-order optimality, relative)",
             f"  seconds         {sol.seconds:.3f}",
             f"  energy          {sol.graph.energy(sol.values):.10g}"]
    if sol.cov is not None:
        lines.append("  covariances     " + ("exact" if covariances_exact(sol) else
                                          "approximate (GBP on a loopy graph: variances typically overconfident)"))
    if sol.graph.get_layout().robots > 1:
        dmin = sol.min_distance()
        line = f"  min distance    {dmin:.4f} m"
        if spec is not None:
            r_star, radius = spec.weights.safety_radius, spec.weights.robot_radius
            line += f" (r* = {r_star:g}, 2 x robot radius = {2 * radius:g}"
            line += ")"
            if dmin < 2 * radius:
                line += ": the robots overlap" + ("" if spec.collisions else " (no collision factors)")
        lines.append(line)
    if sol.comms is not None:
        from unigbp_bench.solvers.distributed import summary_lines

        lines.append(summary_lines(sol.comms))
    return "\n".join(lines)


#: Two solutions of one graph are the same local minimum when their values agree to this, relative to
#: 1 + max |values| (GBP at tol = 1e-9 and GTSAM agree to ~1e-8 where they find the same one).
SAME_MINIMUM_RTOL = 1e-6


def compare_minima(a: Solution, b: Solution) -> tuple[bool, str]:
    """Whether two solutions of the same graph sit at the same local minimum of its energy.

    On a graph with collision hinges the energy is not convex: GBP and GTSAM can both converge, each
    to a stationary point of its own. They are the same minimum when their values agree to
    :data:`SAME_MINIMUM_RTOL`; otherwise both energies (sum_f 0.5 rho^T W rho, at each solution) are
    given, the lower being the better of the two (neither is claimed to be the global minimum).

    Returns
    -------
    same : bool
    text : str
        ``"same local minimum"`` or ``"different local minima (energies Ea vs Eb)"``, Ea of ``a``.
    """
    if a.graph.offsets[-1] != b.graph.offsets[-1]:
        raise ValueError("solutions of different graphs cannot be compared")
    scale = 1.0 + float(np.max(np.abs(b.values), initial=0.0))
    same = bool(np.max(np.abs(a.values - b.values), initial=0.0) <= SAME_MINIMUM_RTOL * scale)
    if same:
        return True, "same local minimum"
    ea, eb = a.graph.energy(a.values), b.graph.energy(b.values)
    return False, f"different local minima (energies {ea:.6g} vs {eb:.6g})"
