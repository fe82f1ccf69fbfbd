"""Solvers: the vectorised GBP engine over the graph IR, and GTSAM (the independent compilation of the
spec, :mod:`unigbp_bench.solvers.gtsam_spec`, and the IR cross-check ``gtsam-ir``)."""

from unigbp_bench.solvers.gbp import GBP, GBPDivergence, solve_gbp

__all__ = ["GBP", "GBPDivergence", "solve_gbp", "solve_gtsam", "solve_gtsam_ir", "solve_spec_gtsam"]


def solve_gtsam(*args, **kwargs):
    """See :func:`unigbp_bench.solvers.gtsam_spec.solve_gtsam` (imports GTSAM on first use)."""
    from unigbp_bench.solvers.gtsam_spec import solve_gtsam as _solve

    return _solve(*args, **kwargs)


def solve_gtsam_ir(*args, **kwargs):
    """See :func:`unigbp_bench.solvers.gtsam_backend.solve_gtsam_ir` (imports GTSAM on first use)."""
    from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir as _solve

    return _solve(*args, **kwargs)


def solve_spec_gtsam(*args, **kwargs):
    """See :func:`unigbp_bench.solvers.gtsam_spec.solve_spec_gtsam` (imports GTSAM on first use)."""
    from unigbp_bench.solvers.gtsam_spec import solve_spec_gtsam as _solve

    return _solve(*args, **kwargs)
