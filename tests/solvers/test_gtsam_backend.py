"""The GTSAM backend against dense solves and hand-derived facts."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import solve_gtsam


@pytest.mark.parametrize("full", [False, True])
def test_linear_graph_matches_dense_solve_and_inverse(full):
    spec = random_spec(np.random.default_rng(5), robots=2, mode="planning", horizon=8, full_weights=full)
    g = ub.compile_spec(spec)
    sol = solve_gtsam(g)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    np.testing.assert_allclose(sol.values, np.linalg.solve(H, rhs), atol=1e-9)
    cov = np.linalg.inv(H)
    o = g.offsets
    for v in range(g.n_variables):
        np.testing.assert_allclose(sol.cov[v], cov[o[v]:o[v + 1], o[v]:o[v + 1]], atol=1e-12, rtol=1e-8)


def test_hard_dynamics_are_satisfied_exactly():
    spec = random_spec(np.random.default_rng(2), robots=1, mode="tracking", horizon=10)
    g = ub.compile_spec(spec)
    sol = solve_gtsam(g, hard_dynamics=True, covariances=False)
    x, u = sol.stack("x")[0], sol.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-10)
    soft = solve_gtsam(g, covariances=False).stack("x")[0]
    assert np.max(np.abs(soft[1:] - soft[:-1] @ spec.A_d.T - sol.stack("u")[0] @ spec.B_d.T)) > 1e-8


def test_collision_graph_matches_dense_gauss_newton_and_lm(dense_gauss_newton):
    doc_spec = ub.parse_spec({
        "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 30},
        "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1]},
        "robots": [{"start": [-2.0, 0.05, 0, 0], "goal": [2.0, 0.05]},
                   {"start": [2.0, -0.05, 0, 0], "goal": [-2.0, -0.05]}]}, "swap.toml")
    g = ub.compile_spec(doc_spec)
    gn = solve_gtsam(g, covariances=False)
    assert gn.converged
    np.testing.assert_allclose(gn.values, dense_gauss_newton(g), atol=1e-7)
    lm = solve_gtsam(g, method="lm", covariances=False)
    np.testing.assert_allclose(lm.values, gn.values, atol=1e-6)
    assert gn.min_distance() > 1.2
