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
    """Solve one planning window with GBP or GTSAM: the MAP of the graph's energy.

    The graph's variables, factors and energy are defined in docs/model.md, sections 2-3. GBP
    passes messages until the belief means stop changing; GTSAM solves the linear system once
    (linear graphs) or by Gauss-Newton (with collision factors). Both must reach the same MAP.

    Options left at None take the spec's ``[solver]`` section, or, for a graph built by hand, the
    defaults of ``unigbp_bench.spec.DEFAULTS`` (docs/model.md, section 8).

    Parameters
    ----------
    problem : Graph, Spec, str or Path
        A graph (``compile_spec`` or built by hand), a validated spec, or a spec file path / the name
        of a shipped spec (``"exp1"``).
    solver : {"gbp", "gtsam"}
        The backend.
    schedule : {"sweep", "flood"}, optional
        GBP only: forward-then-backward in time (exact on trees in one pass) or synchronous.
    max_iters, tol : int, float, optional
        GBP: the iteration limit and the convergence threshold on the change of the belief means
        (in the variables' units). GTSAM: Gauss-Newton iterations (nonlinear graphs only, default 200)
        and the threshold on the step (default 1e-9).
    damping, relinearise_every, relin_step, line_search : optional
        GBP only: message damping in [0, 1), how often (iterations) and how far (fraction in (0, 1])
        the collision hinge is re-linearised, and whether a new linearisation point must not raise
        the energy; see :class:`unigbp_bench.solvers.GBP`.
    covariances : bool
        Compute the marginal covariance of every variable (``Solution.cov``).
    hard_dynamics : bool
        GTSAM only: dynamics as exact constraints (``noiseModel.Constrained``).
    method : {"gauss-newton", "lm"}
        GTSAM only, nonlinear graphs: Gauss-Newton with backtracking or Levenberg-Marquardt.

    Returns
    -------
    Solution
        ``values`` (total_dim,), ``cov`` (a (d, d) array per variable, or None), ``iterations``,
        ``converged``, ``final_change``, ``seconds`` (wall time, s), ``solver``.

    Raises
    ------
    SpecError
        When ``problem`` names a spec file that is missing or malformed.
    unigbp_bench.solvers.GBPDivergence
        When GBP produces non-finite numbers, an indefinite belief or a growing change.
    ValueError
        For an unknown ``solver``.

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


def write_npz(sol: Solution, path) -> Path:
    """Write ``x``, ``u``, ``r`` (planning mode), ``cov_x``, ``iterations``, ``converged`` and the
    solver's name, seconds and final change, atomically."""
    arrays = dict(sol.trajectories())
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
