"""The GBP engine against GTSAM and dense solves: means, covariances, schedules, divergence."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import GBP, GBPDivergence, solve_gbp, solve_gtsam


def max_dev(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def cov_dev(sol_a, sol_b):
    return max(max_dev(ca, cb) for ca, cb in zip(sol_a.cov, sol_b.cov, strict=True))


@pytest.mark.parametrize("robots", [1, 2, 3])
@pytest.mark.parametrize("mode", ["tracking", "planning"])
@pytest.mark.parametrize("seed", [0, 1])
@pytest.mark.parametrize("schedule", ["sweep", "flood"])
def test_random_linear_specs_match_gtsam(robots, mode, seed, schedule):
    rng = np.random.default_rng(1000 * seed + 10 * robots + (mode == "planning"))
    spec = random_spec(rng, robots=robots, mode=mode, horizon=int(rng.integers(5, 16)),
                       full_weights=bool(seed))
    g = ub.compile_spec(spec)
    assert g.is_tree()
    ref = solve_gtsam(g)
    sol = solve_gbp(g, schedule=schedule, tol=1e-12, max_iters=500)
    assert sol.converged
    assert max_dev(sol.values, ref.values) < 1e-8
    assert cov_dev(sol, ref) < 1e-8
    # an independent third opinion: the dense normal equations
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    assert max_dev(np.linalg.solve(H, rhs), ref.values) < 1e-8


@pytest.mark.parametrize("mode,extra", [("tracking", 0), ("planning", 2)])
def test_flooding_is_exact_after_diameter_iterations_on_a_chain(mode, extra):
    """One robot, N steps: messages need N factor hops from x_0 to x_N (plus 2 through r in planning)."""
    N = 25
    spec = random_spec(np.random.default_rng(7), robots=1, mode=mode, horizon=N)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g)
    errors = []
    sol = solve_gbp(g, schedule="flood", max_iters=N + extra, tol=1e-300,
                    callback=lambda it, mu: errors.append(max_dev(mu, ref.values)))
    assert sol.iterations == N + extra
    assert errors[-1] < 1e-9
    assert cov_dev(sol, ref) < 1e-9
    assert errors[0] > 1e-6, "one iteration cannot be exact: the test would not notice a broken schedule"


@pytest.mark.parametrize("mode", ["tracking", "planning"])
def test_sweep_is_exact_after_one_forward_backward_pass(mode):
    spec = random_spec(np.random.default_rng(3), robots=3, mode=mode, horizon=40)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g)
    sol = solve_gbp(g, schedule="sweep", max_iters=1, tol=1e-300)
    assert sol.iterations == 1
    assert max_dev(sol.values, ref.values) < 1e-9
    assert cov_dev(sol, ref) < 1e-9


def test_exp1_gbp_matches_gtsam_means_and_covariances():
    g = ub.compile_spec(ub.load_spec("exp1"))
    ref = solve_gtsam(g)
    for schedule in ("sweep", "flood"):
        sol = solve_gbp(g, schedule=schedule)
        assert sol.converged
        assert max_dev(sol.values, ref.values) < 1e-8, schedule
        assert cov_dev(sol, ref) < 1e-8, schedule


@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_linear_part_of_collision_specs_matches_gtsam(name):
    """The shipped planning specs without their hinges are trees: exact means and covariances."""
    g = ub.compile_spec(ub.load_spec(name), collisions=False)
    ref = solve_gtsam(g)
    sol = solve_gbp(g, schedule="sweep")
    assert max_dev(sol.values, ref.values) < 1e-8
    assert cov_dev(sol, ref) < 1e-8


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_collision_specs_reach_the_gtsam_solution(name):
    spec = ub.load_spec(name)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, covariances=False)
    sol = ub.solve(g, solver="gbp", covariances=False)
    assert ref.converged and sol.converged
    xr, xg = ref.stack("x"), sol.stack("x")
    assert max_dev(xg[..., :2], xr[..., :2]) < 1e-5
    assert max_dev(xg, xr) < 1e-5
    # the hinge works: the unconstrained plan collides, the solved one keeps 2 x robot radius
    free = solve_gtsam(ub.compile_spec(spec, collisions=False), covariances=False)
    assert free.min_distance() < 2 * spec.weights.robot_radius
    assert sol.min_distance() > 2 * spec.weights.robot_radius
    assert abs(sol.min_distance() - ref.min_distance()) < 1e-5


def test_hand_built_graph_with_its_own_templates():
    """The IR does not need a spec: a scalar chain with a loop, checked against a dense solve."""
    g = Graph()
    v = [g.add_variable(0, "x", k, 1) for k in range(6)]
    prior = fac.LinearTemplate("prior", ("x",), (np.eye(1),))
    diff = fac.LinearTemplate("diff", ("x", "x"), (np.eye(1), -np.eye(1)))
    g.add_batch(prior, [v[0], v[3]], np.array([[[4.0]], [[0.5]]]), b=np.array([[1.0], [-2.0]]))
    pairs = [(0, 1), (1, 2), (2, 3), (3, 4), (4, 5), (5, 0)]
    g.add_batch(diff, pairs, 2.0, b=np.array([[0.3]] * 6))
    assert not g.is_tree()
    H, rhs = g.linearised_system(np.zeros(6))
    exact = np.linalg.solve(H, rhs)
    sol = solve_gbp(g, schedule="flood", tol=1e-13, max_iters=2000)
    assert sol.converged
    assert max_dev(sol.values, exact) < 1e-9  # loopy: the means are still exact (Weiss & Freeman)
    # ... but the variances are overconfident
    gbp_var = np.array([c[0, 0] for c in sol.cov])
    assert np.all(gbp_var < np.diag(np.linalg.inv(H)))


def overlapping_triples(prior=0.1):
    """A loopy graph with strong 3-variable couplings x_a + x_b + x_c = 0 on overlapping triples:
    well posed (H is SPD) but undamped flooding diverges on it."""
    g = Graph()
    v = [g.add_variable(0, "x", k, 1) for k in range(4)]
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(1),)), v, prior, b=np.ones((4, 1)))
    sum3 = fac.LinearTemplate("sum3", ("x", "x", "x"), (np.eye(1),) * 3)
    g.add_batch(sum3, [(0, 1, 2), (1, 2, 3), (2, 3, 0), (3, 0, 1)], 1.0, b=np.zeros((4, 1)))
    return g


def test_divergence_is_detected_and_explained():
    g = overlapping_triples()
    H, rhs = g.linearised_system(np.zeros(4))
    assert np.all(np.linalg.eigvalsh(H) > 1.0), "the problem itself is well posed"
    with pytest.raises(GBPDivergence) as err:
        GBP(g).solve(schedule="flood", max_iters=500, tol=1e-12)
    assert 10 <= err.value.iteration < 500
    assert f"iteration {err.value.iteration}" in str(err.value) and "damping 0.5" in str(err.value)
    # the suggestion works, and damping keeps the fixed point: the exact MAP
    sol = GBP(g, damping=0.5).solve(schedule="flood", max_iters=500, tol=1e-12)
    assert sol.converged
    assert max_dev(sol.values, np.linalg.solve(H, rhs)) < 1e-10


def test_damping_keeps_the_fixed_point():
    spec = random_spec(np.random.default_rng(11), robots=2, mode="planning", horizon=10)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g)
    sol = solve_gbp(g, schedule="flood", damping=0.6, tol=1e-12, max_iters=3000)
    assert sol.converged and sol.iterations > 20
    assert max_dev(sol.values, ref.values) < 1e-8
