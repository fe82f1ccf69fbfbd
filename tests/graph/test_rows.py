"""A factor batch's rows (unigbp_bench.graph.rows) against the template's Jacobians on every factor."""

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph
from unigbp_bench.graph.rows import linearised_rows, whitened_rows


def test_hinge_rows_only_where_in_contact_equal_every_factors_jacobians():
    """The hinge's rows are computed only where it has a residual (``silent_where_zero``); they equal the
    template's Jacobians and J v0 - rho(v0) taken over every factor, zero out of contact."""
    rng = np.random.default_rng(3)
    g, r_star, F = Graph(), 1.32, 30
    a = [g.add_variable(0, "x", s, 4, init=rng.normal(size=4)) for s in range(F)]
    b = [g.add_variable(1, "x", s, 4, init=g.init[g.offsets[a[s]]:g.offsets[a[s]] + 4] + np.r_[
        rng.uniform(0.3, 2.5) * np.array([np.cos(s), np.sin(s)]), rng.normal(size=2)]) for s in range(F)]
    t = fac.Collision(4, r_star)
    g.add_batch(t, np.column_stack([a, b]), 1e4 * np.eye(1))
    batch = g.batches[0]
    J, rhs = linearised_rows(g, batch, g.init)
    xs = [g.gather(g.init, batch.var_ids[:, j]) for j in range(2)]
    J_all = np.concatenate(t.jacobians(xs), axis=2)
    rhs_all = np.einsum("fdk,fk->fd", J_all, np.concatenate(xs, axis=1)) - t.residual(xs)
    np.testing.assert_array_equal(J, J_all)
    np.testing.assert_allclose(rhs, rhs_all, rtol=0, atol=1e-15)
    contact = t.residual(xs)[:, 0] > 0
    assert 0 < contact.sum() < F and not np.any(J[~contact]) and not np.any(rhs[~contact])
    A, c = whitened_rows(g, batch, g.init)
    np.testing.assert_allclose(A, 100.0 * J_all, rtol=1e-15)
    np.testing.assert_allclose(c, 100.0 * rhs_all, rtol=1e-15, atol=1e-15)
