"""Solvers over the graph IR: the vectorised GBP engine and the GTSAM reference backend."""

from unigbp_bench.solvers.gbp import GBP, GBPDivergence, solve_gbp

__all__ = ["GBP", "GBPDivergence", "solve_gbp", "solve_gtsam"]


def solve_gtsam(*args, **kwargs):
    """See :func:`unigbp_bench.solvers.gtsam_backend.solve_gtsam` (imports GTSAM on first use)."""
    from unigbp_bench.solvers.gtsam_backend import solve_gtsam as _solve

    return _solve(*args, **kwargs)
