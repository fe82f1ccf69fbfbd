"""The GBP driver against GTSAM and dense solves: means, covariances, divergence, relinearisation and
line search, the verdict."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import GBP, GBPDivergence, solve_gbp, solve_gtsam
from unigbp_bench.solvers.gbp import FloodSchedule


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
    ref = solve_gtsam(g, spec=spec)
    sol = solve_gbp(g, schedule=schedule, tol=1e-12, max_iters=500)
    assert sol.converged
    assert max_dev(sol.values, ref.values) < 1e-8
    assert cov_dev(sol, ref) < 1e-8
    # an independent third opinion: the dense normal equations
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    assert max_dev(np.linalg.solve(H, rhs), ref.values) < 1e-8

def test_exp1_gbp_matches_gtsam_means_and_covariances():
    spec = ub.load_spec("exp1")
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec)
    for schedule in ("sweep", "flood"):
        sol = solve_gbp(g, schedule=schedule)
        assert sol.converged
        assert max_dev(sol.values, ref.values) < 1e-8, schedule
        assert cov_dev(sol, ref) < 1e-8, schedule

@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_linear_part_of_collision_specs_matches_gtsam(name):
    """The shipped planning specs without their hinges are trees: exact means and covariances."""
    spec = ub.load_spec(name)
    g = ub.compile_spec(spec, collisions=False)
    ref = solve_gtsam(g, spec=spec)
    sol = solve_gbp(g, schedule="sweep")
    assert max_dev(sol.values, ref.values) < 1e-8
    assert cov_dev(sol, ref) < 1e-8

@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_collision_specs_reach_the_gtsam_solution(name):
    spec = ub.load_spec(name)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    sol = ub.solve(g, solver="gbp", covariances=False)
    assert ref.converged and sol.converged
    xr, xg = ref.stack("x"), sol.stack("x")
    assert max_dev(xg[..., :2], xr[..., :2]) < 1e-5
    assert max_dev(xg, xr) < 1e-5
    # the hinge works: the unconstrained plan collides, the solved one keeps 2 x robot radius
    free = solve_gtsam(ub.compile_spec(spec, collisions=False), spec=spec, covariances=False)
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
    ref = solve_gtsam(g, spec=spec)
    sol = solve_gbp(g, schedule="flood", damping=0.6, tol=1e-12, max_iters=3000)
    assert sol.converged and sol.iterations > 20
    assert max_dev(sol.values, ref.values) < 1e-8

@pytest.mark.parametrize("name", ["exp2", "exp3"])
@pytest.mark.parametrize("schedule", ["cluster", "robots"])
def test_chain_schedules_reach_the_gtsam_solution_on_collision_specs(name, schedule):
    spec = ub.load_spec(name)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    sol = solve_gbp(g, schedule=schedule, covariances=False)
    assert sol.converged and sol.residual < 1e-8
    assert max_dev(sol.stack("x")[..., :2], ref.stack("x")[..., :2]) < 1e-5
    assert abs(g.energy(sol.values) - g.energy(ref.values)) < 1e-8 * g.energy(ref.values)
    if schedule == "cluster":  # Gauss-Newton on an exact inner solve: as many steps as GTSAM's, about
        assert sol.iterations <= 2 * ref.iterations + 5

def test_hinges_inactive_at_the_answer_cost_one_exact_pass():
    """exp3's first 2 s: the robots never come within r*, so the collision hinges are zero at the seed and
    at the answer; the cluster pass solves that linear model exactly, and the driver says so after it."""
    spec = ub.load_spec("exp3", overrides=["time.horizon=20"])
    g = ub.compile_spec(spec)
    free = solve_gtsam(ub.compile_spec(spec, collisions=False), spec=spec, covariances=False)
    sol = solve_gbp(g, schedule="cluster", covariances=False)
    assert sol.converged and sol.iterations == 1 and sol.residual < 1e-8
    assert max_dev(sol.values, free.values) < 1e-9
    assert ub.solve(spec, "gtsam").min_distance() > spec.weights.safety_radius  # inactive indeed


def scalar_lqr_graph(sigma_dynamics: float, N: int = 30) -> Graph:
    """GTSAM's scalar LQR example with soft dynamics: x_{k+1} = x_k + 0.1 u_k, x_0 = 1, Q = R = 1."""
    g = Graph()
    X = [g.add_variable(0, "x", k, 1) for k in range(N + 1)]
    U = [g.add_variable(0, "u", k, 1) for k in range(N)]
    g.add_batch(fac.start(1), [X[0]], 1e6 * np.eye(1), b=np.array([[1.0]]))
    g.add_batch(fac.dynamics(np.eye(1), np.array([[0.1]])), np.stack([X[:-1], U, X[1:]], axis=1),
                sigma_dynamics ** -2 * np.eye(1), b=np.zeros((N, 1)))
    g.add_batch(fac.effort(1), U, np.eye(1), b=np.zeros((N, 1)))
    g.add_batch(fac.tracking(1), X, np.eye(1), b=np.zeros((N + 1, 1)))
    return g

def whitened_lstsq(g: Graph) -> np.ndarray:
    """The exact MAP, well conditioned: least squares (QR/SVD) on the whitened Jacobian, never the
    normal equations (whose condition number is the square)."""
    o = g.offsets
    rows, rhs = [], []
    for b in g.batches:
        U = np.swapaxes(np.linalg.cholesky(b.W), 1, 2)
        Js = b.template.jacobians([np.zeros((len(b), d)) for d in b.template.dims], b.params)
        for f in range(len(b)):
            r = np.zeros((b.template.dim, o[-1]))
            for j, v in enumerate(b.var_ids[f]):
                r[:, o[v]:o[v + 1]] = U[f] @ Js[j][f]
            rows.append(r)
            rhs.append(U[f] @ b.params["b"][f])
    return np.linalg.lstsq(np.vstack(rows), np.concatenate(rhs), rcond=None)[0]

@pytest.mark.parametrize("sigma_dynamics", [1e-4, 1e-5, 1e-6])
@pytest.mark.parametrize("schedule", ["sweep", "cluster", "flood"])
def test_stiff_dynamics_give_the_exact_map(sigma_dynamics, schedule):
    g = scalar_lqr_graph(sigma_dynamics)
    exact = whitened_lstsq(g)
    u = g.ids("u").ravel()
    sol = solve_gbp(g, schedule=schedule, covariances=False, max_iters=3000)
    assert sol.converged and sol.residual < 1e-12
    assert max_dev(sol.values[u], exact[u]) < 1e-8 * np.max(np.abs(exact[u]))
    gt = solve_gtsam(g, covariances=False)  # QR elimination: GTSAM's Cholesky refuses this graph
    assert max_dev(gt.values[u], exact[u]) < 1e-8 * np.max(np.abs(exact[u]))

def test_stiff_exp1_spec_file_solves_with_both_solvers(tmp_path):
    from unigbp_bench.studies import shipped_specs

    text = shipped_specs()["exp1"].read_text()
    assert "sigma_dynamics = 1e-2" in text
    path = tmp_path / "exp1_stiff.toml"
    path.write_text(text.replace("sigma_dynamics = 1e-2", "sigma_dynamics = 1e-6"))
    spec = ub.load_spec(path)
    assert spec.weights.sigma_dynamics == 1e-6
    g = ub.compile_spec(spec)
    gbp, gt = ub.solve(g, solver="gbp", covariances=False), ub.solve(g, solver="gtsam", spec=spec, covariances=False)
    assert gbp.converged and gt.converged
    u_gbp, u_gt = gbp.stack("u"), gt.stack("u")
    assert max_dev(u_gbp, u_gt) < 1e-6 * np.max(np.abs(u_gt))
    assert max_dev(gbp.stack("x"), gt.stack("x")) < 1e-8

class _StaleDynamics(FloodSchedule):
    """A broken schedule: flooding that never updates the dynamics factors' messages. The means settle
    (nothing changes any more), at a point that is not the MAP: a wrong fixed point."""

    def update(self, eb, settings):
        if self.reduced.graph.batches[eb.index].name != "dynamics":
            super().update(eb, settings)

def test_a_wrong_fixed_point_is_reported_unconverged_with_its_residual():
    spec = random_spec(np.random.default_rng(5), robots=1, mode="tracking", horizon=8)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    broken = GBP(g)
    broken.schedules["flood"] = _StaleDynamics(broken.reduced, broken.state)
    sol = broken.solve(schedule="flood", tol=1e-12, max_iters=200, covariances=False)
    assert sol.final_change < 1e-12, "the means did settle"
    assert max_dev(sol.values, ref.values) > 1e-3, "... at a wrong point"
    assert not sol.converged and sol.residual > 1e-4
    good = solve_gbp(g, schedule="flood", tol=1e-12, max_iters=200, covariances=False)
    assert good.converged and good.residual < 1e-10

@pytest.mark.parametrize("schedule", ["robots", "cluster"])
@pytest.mark.parametrize("relinearise_every", [2, 3])
def test_full_relinearisation_steps_every_few_iterations_converge(schedule, relinearise_every):
    """relin_step = 1 with relinearise_every >= 2: with backtracking on the energy and the residual
    verdict it reaches GTSAM's answer, the robots kept apart."""
    spec = ub.load_spec("exp3")
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    sol = solve_gbp(g, schedule=schedule, relin_step=1.0, relinearise_every=relinearise_every, covariances=False)
    assert sol.converged and sol.residual < 1e-8
    assert max_dev(sol.stack("x")[..., :2], ref.stack("x")[..., :2]) < 1e-5
    assert sol.min_distance() > 2 * spec.weights.robot_radius

def test_without_line_search_a_full_step_cycles_and_is_reported():
    """The failure the line search prevents: full Gauss-Newton steps jump between hinge active sets.
    The cluster schedule's step in the hinges' coordinates lands on the minimum without one."""
    g = ub.compile_spec(ub.load_spec("exp3"))
    sol = solve_gbp(g, schedule="cluster", relin_step=1.0, relinearise_every=2, line_search=False,
                    newton=False, max_iters=60, covariances=False)
    assert not sol.converged
    assert sol.min_distance() < 1.0  # the cycling state: robots far inside r* = 1.32 m
    step = solve_gbp(g, schedule="cluster", relin_step=1.0, relinearise_every=2, line_search=False,
                     max_iters=60, covariances=False)
    assert step.converged and step.residual < 1e-8 and step.iterations <= 5
    ref = solve_gtsam(g, spec=ub.load_spec("exp3"), covariances=False)
    assert max_dev(step.stack("x")[..., :2], ref.stack("x")[..., :2]) < 1e-5
