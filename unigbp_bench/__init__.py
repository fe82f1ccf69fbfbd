"""unigbp_bench: Gaussian Belief Propagation for multi-robot planning, control and estimation.

Data flow: spec (TOML) -> graph IR -> solver (GBP or GTSAM) -> study -> report.

>>> import unigbp_bench as ub
>>> spec = ub.load_spec("exp1")                     # a shipped spec, or a path
>>> graph = ub.compile_spec(spec)                   # the graph IR
>>> sol = ub.solve(graph, solver="gbp")             # or solver="gtsam", spec=spec
>>> sol.trajectories()["u"].shape                   # (robots, N, m)
(2, 200, 2)
"""

from unigbp_bench.graph import FactorBatch, Graph, Solution, compile_spec
from unigbp_bench.spec import Spec, SpecError, load_spec, parse_spec

__version__ = "0.1.0"

__all__ = ["FactorBatch", "Graph", "Solution", "Spec", "SpecError", "compile_spec", "load_spec",
           "parse_spec", "solve"]


def solve(problem, solver: str = "gbp", **options) -> Solution:
    """Solve a spec or a graph with GBP or GTSAM (the options of :func:`unigbp_bench.api.solve`)."""
    from unigbp_bench.api import solve as _solve

    return _solve(problem, solver=solver, **options)


def _same_doc_as_api_solve() -> None:
    """``help(ub.solve)`` shows the full docstring of :func:`unigbp_bench.api.solve` (one source)."""
    from unigbp_bench import api

    solve.__doc__ = api.solve.__doc__


_same_doc_as_api_solve()
