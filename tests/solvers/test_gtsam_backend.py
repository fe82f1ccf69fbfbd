"""The GTSAM backend against dense solves and hand-derived facts."""

import gtsam
import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import solve_gbp, solve_gtsam
from unigbp_bench.solvers.gtsam_backend import linear_factors, qr_marginals


@pytest.mark.parametrize("full", [False, True])
def test_linear_graph_matches_dense_solve_and_inverse(full):
    spec = random_spec(np.random.default_rng(5), robots=2, mode="planning", horizon=8, full_weights=full)
    g = ub.compile_spec(spec)
    sol = solve_gtsam(g, spec=spec)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    np.testing.assert_allclose(sol.values, np.linalg.solve(H, rhs), atol=1e-9)
    cov = np.linalg.inv(H)
    o = g.offsets
    for v in range(g.n_variables):
        np.testing.assert_allclose(sol.cov[v], cov[o[v]:o[v + 1], o[v]:o[v + 1]], atol=1e-12, rtol=1e-8)


def test_hard_dynamics_are_satisfied_exactly():
    spec = random_spec(np.random.default_rng(2), robots=1, mode="tracking", horizon=10)
    g = ub.compile_spec(spec)
    sol = solve_gtsam(g, spec=spec, hard_dynamics=True, covariances=False)
    x, u = sol.stack("x")[0], sol.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-10)
    soft = solve_gtsam(g, spec=spec, covariances=False).stack("x")[0]
    assert np.max(np.abs(soft[1:] - soft[:-1] @ spec.A_d.T - sol.stack("u")[0] @ spec.B_d.T)) > 1e-8


@pytest.mark.slow
def test_collision_graph_matches_dense_gauss_newton_and_lm(dense_gauss_newton):
    doc_spec = ub.parse_spec({
        "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 30},
        "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1]},
        "robots": [{"start": [-2.0, 0.05, 0, 0], "goal": [2.0, 0.05]},
                   {"start": [2.0, -0.05, 0, 0], "goal": [-2.0, -0.05]}]}, "swap.toml")
    g = ub.compile_spec(doc_spec)
    gn = solve_gtsam(g, spec=doc_spec, covariances=False)
    assert gn.converged
    np.testing.assert_allclose(gn.values, dense_gauss_newton(g), atol=1e-7)
    lm = solve_gtsam(g, spec=doc_spec, method="lm", covariances=False)
    np.testing.assert_allclose(lm.values, gn.values, atol=1e-6)
    assert gn.min_distance() > 1.2


def _spring_mass(sigma_dynamics: float, horizon: int):
    """GTSAM's spring-mass LQR example (dt = 0.005, Q = R = I) as a tracking spec to rest."""
    return ub.parse_spec({
        "mode": "tracking", "time": {"dt": 0.005, "horizon": horizon},
        "model": {"type": "linear", "A": [[1.0, 0.005], [-0.005, 1.0]], "B": [[0.0], [0.005]]},
        "weights": {"Q": [1.0, 1.0], "R": [1.0], "sigma_dynamics": sigma_dynamics},
        "robots": [{"start": [1.0, 0.0], "reference": {"type": "state", "value": [0.0, 0.0]}}]}, "spring.toml")


def test_qr_marginals_match_the_dense_inverse():
    spec = random_spec(np.random.default_rng(7), robots=2, mode="tracking", horizon=12, full_weights=True)
    g = ub.compile_spec(spec)
    gfg = gtsam.GaussianFactorGraph()
    for jf in linear_factors(g):
        gfg.add(jf)
    covs = qr_marginals(gfg, g.n_variables)
    H, _ = g.linearised_system(np.zeros_like(g.init))
    cov = np.linalg.inv(H)
    o = g.offsets
    for v in range(g.n_variables):
        np.testing.assert_allclose(covs[v], cov[o[v]:o[v + 1], o[v]:o[v + 1]], atol=1e-12, rtol=1e-8)


@pytest.mark.slow
def test_stiff_spring_mass_gets_covariances_equal_to_gbp():
    """sigma_dynamics = 1e-5 over 1000 steps: GTSAM's Cholesky marginals refuse (indeterminate); the QR
    route gives the chain kernel's exact covariances to 1e-8 relative."""
    spec = _spring_mass(1e-5, 1000)
    g = ub.compile_spec(spec)
    ref = solve_gbp(g)
    sol = solve_gtsam(g, spec=spec)
    scale = max(np.abs(c).max() for c in ref.cov)
    worst = max(np.abs(a - b).max() for a, b in zip(sol.cov, ref.cov, strict=True))
    assert worst <= 1e-8 * scale
    np.testing.assert_allclose(sol.values, ref.values, atol=1e-8)
