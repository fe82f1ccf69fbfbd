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
from unigbp_bench.io import atomic_savez
from unigbp_bench.spec import Spec, load_spec

SOLVERS = ("gbp", "gtsam")


def as_graph(problem) -> Graph:
    """A Graph from a Graph, a Spec, or a spec path / shipped name."""
    if isinstance(problem, Graph):
        return problem
    if isinstance(problem, str | Path):
        problem = load_spec(problem)
    if isinstance(problem, Spec):
        return compile_spec(problem)
    raise TypeError(f"expected a Graph, a Spec or a spec path, got {type(problem).__name__}")


def solve(problem, solver: str = "gbp", *, schedule: str | None = None, max_iters: int | None = None,
          tol: float | None = None, damping: float | None = None, relinearise_every: int | None = None,
          relin_step: float | None = None, line_search: bool | None = None, covariances: bool = True,
          hard_dynamics: bool = False,
          method: str = "gauss-newton") -> Solution:
    """Solve one planning window with GBP or GTSAM.

    Options left at None take the spec's ``[solver]`` section (or its defaults, see the README).

    Parameters
    ----------
    problem : Graph, Spec, str or Path
    solver : {"gbp", "gtsam"}
    schedule : {"sweep", "flood"}, optional
        GBP only.
    max_iters, tol : int, float, optional
        GBP: iterations and the convergence threshold on the change of the means. GTSAM:
        Gauss-Newton iterations (nonlinear graphs only) and the threshold on the step.
    damping, relinearise_every, relin_step, line_search : optional
        GBP only; see :class:`unigbp_bench.solvers.GBP`.
    covariances : bool
        Compute marginal covariances.
    hard_dynamics : bool
        GTSAM only: dynamics as exact constraints.
    method : {"gauss-newton", "lm"}
        GTSAM only, nonlinear graphs.
    """
    graph = as_graph(problem)
    spec = graph.meta.get("spec")
    s = spec.solver if spec is not None else None

    def pick(value, name, default):
        if value is not None:
            return value
        return getattr(s, name) if s is not None else default

    if solver == "gbp":
        from unigbp_bench.solvers.gbp import solve_gbp

        return solve_gbp(graph, schedule=pick(schedule, "schedule", "sweep"),
                         max_iters=pick(max_iters, "max_iters", 2000), tol=pick(tol, "tol", 1e-9),
                         damping=pick(damping, "damping", 0.0),
                         relinearise_every=pick(relinearise_every, "relinearise_every", 1),
                         relin_step=pick(relin_step, "relin_step", 0.5),
                         line_search=pick(line_search, "line_search", True), covariances=covariances)
    if solver == "gtsam":
        from unigbp_bench.solvers.gtsam_backend import solve_gtsam

        return solve_gtsam(graph, hard_dynamics=hard_dynamics, method=method,
                           max_iters=max_iters if max_iters is not None else 200,
                           tol=tol if tol is not None else 1e-9, covariances=covariances)
    raise ValueError(f"solver must be one of {SOLVERS}, got {solver!r}")


def covariances_exact(sol: Solution) -> bool:
    """Whether ``sol.cov`` are the exact marginals of its (linearised) graph: GTSAM's always are; GBP's
    only on a tree. On a loopy graph GBP's variances are approximate, typically overconfident."""
    return not sol.solver.startswith("gbp") or sol.graph.is_tree()


def write_npz(sol: Solution, path) -> Path:
    """Write ``x``, ``u``, ``r`` (planning mode), ``cov_x``, ``cov_exact`` (False: GBP on a loopy graph,
    approximate covariances), ``iterations``, ``converged`` and the solver's name, seconds and final
    change, atomically."""
    arrays = dict(sol.trajectories())
    if sol.cov is not None:
        arrays["cov_exact"] = np.bool_(covariances_exact(sol))
    arrays.update(iterations=np.int64(sol.iterations), converged=np.bool_(sol.converged),
                  final_change=np.float64(sol.final_change), seconds=np.float64(sol.seconds),
                  solver=np.str_(sol.solver), min_distance=np.float64(sol.min_distance()))
    return atomic_savez(path, **arrays)


def summary(sol: Solution) -> str:
    """The one-paragraph summary ``unigbp-bench solve`` prints."""
    spec = sol.graph.meta.get("spec")
    name = spec.name if spec is not None else "graph"
    lines = [f"{name}: {sol.solver}, {sol.graph.n_variables} variables, {sol.graph.n_factors} factors",
             f"  iterations      {sol.iterations}",
             f"  converged       {'yes' if sol.converged else 'NO'}",
             f"  final change    {sol.final_change:.3g}",
             f"  seconds         {sol.seconds:.3f}"]
    if sol.cov is not None:
        lines.append("  covariances     " + ("exact" if covariances_exact(sol) else
                                          "approximate (GBP on a loopy graph: variances typically overconfident)"))
    if sol.graph.meta.get("robots", 1) > 1:
        dmin = sol.min_distance()
        line = f"  min distance    {dmin:.4f} m"
        if spec is not None:
            r_star, radius = spec.weights.safety_radius, spec.weights.robot_radius
            line += f" (r* = {r_star:g}, 2 x robot radius = {2 * radius:g}"
            line += ")"
            if dmin < 2 * radius:
                line += ": the robots overlap" + ("" if spec.collisions else " (no collision factors)")
        lines.append(line)
    return "\n".join(lines)
