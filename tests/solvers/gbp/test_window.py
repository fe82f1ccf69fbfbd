"""Receding windows: a window advanced in place against a new engine warm-started from it."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.solvers import GBP, solve_gtsam


def _receding_windows(name="exp3", N=12):
    """Two windows of a spec, one step apart, from different start states: same variables and factors."""
    spec = ub.load_spec(name)
    starts = np.array([r.start for r in spec.robots], dtype=float)
    later = starts + np.array([0.05, -0.02, 0.1, 0.0])
    cov = np.broadcast_to(1e-4 * np.eye(4), (2, 4, 4))
    return (ub.compile_spec(spec, horizon=N, starts=starts),
            ub.compile_spec(spec, t0=spec.dt, horizon=N, starts=later, start_cov=cov))

def _copy_numbers(dst, src):
    for a, b in zip(dst.batches, src.batches, strict=True):
        assert a.name == b.name and np.array_equal(a.var_ids, b.var_ids)
        a.W, a.params = b.W, b.params
    dst.set_init(src.init)

@pytest.mark.parametrize("schedule", ["sweep", "cluster"])
def test_advance_in_place_equals_a_new_warm_started_engine(schedule):
    """A window moved forward in place (its numbers rewritten, GBP.advance) holds the state a new engine
    warm-started from it would, and solves to the same answer, GTSAM's."""
    g1, g2 = _receding_windows()
    moved = GBP(g1, schedule=schedule)
    moved.solve(covariances=False)
    fresh = GBP(g2, schedule=schedule)
    fresh.warm_start(moved, shift=1)
    _copy_numbers(g1, g2)
    moved.advance(1)
    np.testing.assert_array_equal(moved.msg_eta, fresh.msg_eta)
    np.testing.assert_array_equal(moved.msg_lam, fresh.msg_lam)
    np.testing.assert_array_equal(moved.lin_point, fresh.lin_point)
    np.testing.assert_allclose(moved.prior_lam, fresh.prior_lam, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(moved.prior_eta, fresh.prior_eta, rtol=1e-13, atol=1e-13)
    a, b = moved.solve(covariances=False), fresh.solve(covariances=False)
    assert a.converged and b.converged and a.iterations == b.iterations
    np.testing.assert_allclose(a.values, b.values, atol=1e-12)
    ref = solve_gtsam(g2, spec=ub.load_spec("exp3"), covariances=False)
    np.testing.assert_allclose(a.values, ref.values, atol=1e-6)
