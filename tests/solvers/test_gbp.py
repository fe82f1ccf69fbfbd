"""The GBP engine against GTSAM and dense solves: means, covariances, schedules, divergence."""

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


# --- the second-generation engine: schedules, stiff numerics, the verdict ---------------------------


@pytest.mark.parametrize("name", ["exp2", "exp3"])
@pytest.mark.parametrize("schedule", ["cluster", "robots"])
def test_chain_schedules_reach_the_gtsam_solution_on_collision_specs(name, schedule):
    g = ub.compile_spec(ub.load_spec(name))
    ref = solve_gtsam(g, covariances=False)
    sol = solve_gbp(g, schedule=schedule, covariances=False)
    assert sol.converged and sol.residual < 1e-8
    assert max_dev(sol.stack("x")[..., :2], ref.stack("x")[..., :2]) < 1e-5
    assert abs(g.energy(sol.values) - g.energy(ref.values)) < 1e-8 * g.energy(ref.values)
    if schedule == "cluster":  # Gauss-Newton on an exact inner solve: as many steps as GTSAM's, about
        assert sol.iterations <= 2 * ref.iterations + 5


def test_cluster_covariances_are_exact_on_a_loopy_graph():
    """Robots of one step as one node: a junction tree, so even the loopy graph's variances are exact
    (the per-robot schedule, loopy BP, gets exact means but not exact variances on the same graph)."""
    spec = ub.load_spec("exp3")
    g0 = ub.compile_spec(spec)
    g = g0.linearised(solve_gtsam(g0, covariances=False).values)  # the hinge frozen: linear and loopy
    assert not g.is_tree()
    ref = solve_gtsam(g)
    cl = solve_gbp(g, schedule="cluster")
    assert cl.iterations == 1 and cl.converged
    assert max_dev(cl.values, ref.values) < 1e-8
    assert cov_dev(cl, ref) < 1e-8
    rb = solve_gbp(g, schedule="robots", tol=1e-12, max_iters=5000)
    X = g.ids("x").ravel()
    var_rb = np.array([np.trace(rb.cov[v]) for v in X])
    var_ref = np.array([np.trace(ref.cov[v]) for v in X])
    assert max_dev(rb.values, ref.values) < 1e-8
    assert np.max(np.abs(var_rb / var_ref - 1)) > 1e-5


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
    gbp, gt = ub.solve(g, solver="gbp", covariances=False), ub.solve(g, solver="gtsam", covariances=False)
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
    g = ub.compile_spec(random_spec(np.random.default_rng(5), robots=1, mode="tracking", horizon=8))
    ref = solve_gtsam(g, covariances=False)
    broken = GBP(g)
    broken.schedules["flood"] = _StaleDynamics(broken.reduced, broken.state)
    sol = broken.solve(schedule="flood", tol=1e-12, max_iters=200, covariances=False)
    assert sol.final_change < 1e-12, "the means did settle"
    assert max_dev(sol.values, ref.values) > 1e-3, "... at a wrong point"
    assert not sol.converged and sol.residual > 1e-4
    good = solve_gbp(g, schedule="flood", tol=1e-12, max_iters=200, covariances=False)
    assert good.converged and good.residual < 1e-10


def energy_differences(e: GBP, x: np.ndarray, h: float) -> np.ndarray:
    """Central differences of the engine's energy at padded values x, on its active coordinates."""
    fd = np.zeros_like(x)
    for v, i in zip(*np.nonzero(e.active), strict=True):
        step = np.zeros_like(x)
        step[v, i] = h
        fd[v, i] = (e.energy(x + step) - e.energy(x - step)) / (2 * h)
    return fd


def test_the_gradient_is_the_energys_derivative():
    """The compiled gradient against central differences of the energy (quadratic: exact up to rounding)."""
    g = ub.compile_spec(random_spec(np.random.default_rng(4), robots=2, mode="planning", horizon=6))
    e = GBP(g)
    x = np.where(e.active, np.random.default_rng(1).normal(size=e.means.shape), 0.0)
    grad, size = e.gradient(x)
    fd = energy_differences(e, x, 1e-3)
    assert np.abs(grad - fd).max() < 1e-6 * (1 + np.abs(fd).max())
    assert np.all(size >= np.abs(grad) - 1e-12) and np.all(size[e.active] > 0)


def test_the_residual_is_first_order_optimality():
    """At the exact MAP the residual is rounding-sized; moved off it by eps, it grows like eps."""
    g = ub.compile_spec(random_spec(np.random.default_rng(2), robots=2, mode="planning", horizon=10))
    e = GBP(g)
    e.solve(covariances=False)
    assert e.residual() < 1e-13
    e.means[e.active] += 1e-4
    assert 1e-8 < e.residual() < 1e-2


@pytest.mark.parametrize("schedule", ["sweep", "cluster"])
def test_one_exact_pass_on_trees(schedule):
    spec = random_spec(np.random.default_rng(9), robots=3, mode="planning", horizon=30)
    g = ub.compile_spec(spec, collisions=False)
    ref = solve_gtsam(g)
    sol = solve_gbp(g, schedule=schedule)
    assert sol.iterations == 1 and sol.converged
    assert max_dev(sol.values, ref.values) < 1e-9
    assert cov_dev(sol, ref) < 1e-9


def test_chain_schedules_refuse_a_graph_without_chains():
    """Two non-leaf variables of one robot at one step: no chain in time; flooding still solves it."""
    g = Graph()
    a, b = g.add_variable(0, "x", 0, 1), g.add_variable(0, "r", 0, 1)
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(1),)), [a, b], 1.0, b=np.array([[1.0], [3.0]]))
    diff = fac.LinearTemplate("diff", ("x", "r"), (np.eye(1), -np.eye(1)))
    g.add_batch(diff, [(a, b), (a, b)], 1.0, b=np.zeros((2, 1)))
    for schedule in ("sweep", "cluster"):
        with pytest.raises(ValueError, match="flood"):
            solve_gbp(g, schedule=schedule)
    H, rhs = g.linearised_system(np.zeros(2))
    assert max_dev(solve_gbp(g, schedule="flood", tol=1e-13).values, np.linalg.solve(H, rhs)) < 1e-10


@pytest.mark.parametrize("schedule", ["robots", "cluster"])
@pytest.mark.parametrize("relinearise_every", [2, 3])
def test_full_relinearisation_steps_every_few_iterations_converge(schedule, relinearise_every):
    """relin_step = 1 with relinearise_every >= 2 used to end unconverged with the robots 0.154 m apart;
    with backtracking on the energy and the residual verdict it reaches GTSAM's answer."""
    spec = ub.load_spec("exp3")
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, covariances=False)
    sol = solve_gbp(g, schedule=schedule, relin_step=1.0, relinearise_every=relinearise_every, covariances=False)
    assert sol.converged and sol.residual < 1e-8
    assert max_dev(sol.stack("x")[..., :2], ref.stack("x")[..., :2]) < 1e-5
    assert sol.min_distance() > 2 * spec.weights.robot_radius


def test_without_line_search_a_full_step_cycles_and_is_reported():
    """The failure the line search prevents: full steps jump between hinge active sets."""
    g = ub.compile_spec(ub.load_spec("exp3"))
    sol = solve_gbp(g, schedule="cluster", relin_step=1.0, relinearise_every=2, line_search=False,
                    max_iters=60, covariances=False)
    assert not sol.converged
    assert sol.min_distance() < 1.0  # the cycling state: robots far inside r* = 1.32 m


def reversed_order_graph(robots, seed=3):
    """Hand-built: 2-D states, dynamics written (x_{k+1}, u_k, x_k) with the 1-D leaf u in the middle,
    a rank-1 pairwise factor on (x_{k+1}, x_k), and (robots > 1) cross factors (x^1_k, x^0_k) at odd
    steps: chain factors whose slot order is the reverse of the node order, mixed dimensions
    (padding), a loop through the robots."""
    rng = np.random.default_rng(seed)

    def spd(d):
        A = rng.normal(size=(d, d))
        return A @ A.T + d * np.eye(d)

    g, n, T = Graph(), 2, 5
    x = [[g.add_variable(r, "x", k, n) for k in range(T + 1)] for r in range(robots)]
    u = [[g.add_variable(r, "u", k, 1) for k in range(T)] for r in range(robots)]
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[r][0] for r in range(robots)], spd(n),
                b=rng.normal(size=(robots, n)))
    dyn = fac.LinearTemplate("dyn", ("x", "u", "x"), (np.eye(n), -rng.normal(size=(n, 1)), -rng.normal(size=(n, n))))
    ids = [(x[r][k + 1], u[r][k], x[r][k]) for r in range(robots) for k in range(T)]
    g.add_batch(dyn, ids, spd(n), b=rng.normal(size=(len(ids), n)))
    g.add_batch(fac.LinearTemplate("effort", ("u",), (np.eye(1),)), [v for ur in u for v in ur], np.array([[2.0]]),
                b=rng.normal(size=(robots * T, 1)))
    sm = fac.LinearTemplate("sm", ("x", "x"), (np.array([[1.0, 0.5]]), np.array([[-1.0, 0.2]])))
    g.add_batch(sm, [(x[r][k + 1], x[r][k]) for r in range(robots) for k in range(T)], np.array([[3.0]]),
                b=rng.normal(size=(robots * T, 1)))
    if robots > 1:
        steps = range(1, T + 1, 2)
        cross = fac.LinearTemplate("cross", ("x", "x"), (np.eye(n), -np.eye(n)))
        g.add_batch(cross, [(x[1][k], x[0][k]) for k in steps], 0.7 * np.eye(n), b=rng.normal(size=(len(steps), n)))
    return g


@pytest.mark.parametrize("robots,schedule", [(1, "sweep"), (1, "cluster"), (2, "cluster"), (3, "cluster")])
def test_reversed_slot_order_chains_give_exact_means_and_covariances(robots, schedule):
    """Means and every marginal covariance (the leaves' through the pairwise chain belief, _pair_cov,
    with swapped slots) against the dense normal equations; exact in one pass (tree, or cluster)."""
    g = reversed_order_graph(robots)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    S, o = np.linalg.inv(H), g.offsets
    sol = solve_gbp(g, schedule=schedule, tol=1e-13)
    assert sol.converged and sol.iterations == 1
    assert max_dev(sol.values, np.linalg.solve(H, rhs)) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12


def test_reversed_slot_order_loopy_means_and_gradient():
    """Loopy (3 robots): sweep and flood reach the dense means; the gradient on this graph (leaves
    absorbed, swapped slots, padding) equals central differences of the energy."""
    g = reversed_order_graph(3)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    exact = np.linalg.solve(H, rhs)
    for schedule in ("sweep", "flood"):
        sol = GBP(g).solve(schedule=schedule, tol=1e-13, max_iters=3000, covariances=False)
        assert sol.converged and sol.residual < 1e-8
        assert max_dev(sol.values, exact) < 1e-10, schedule
    e = GBP(g)
    x = np.where(e.active, np.random.default_rng(2).normal(size=e.means.shape), 0.0)
    grad, size = e.gradient(x)
    fd = energy_differences(e, x, 1e-4)
    assert np.abs(grad - fd).max() < 1e-7 * (1 + np.abs(fd).max())
    assert np.all(grad[~e.active] == 0.0) and np.all(size >= np.abs(grad))


@pytest.mark.parametrize("schedule", ["sweep", "cluster", "flood"])
def test_a_robot_known_only_through_another_is_solved_exactly(schedule):
    """Robot 1 has a prior on its second coordinate only; its first is fixed by one rank-1 cross
    factor to robot 0 at the last step (a tree). In sweep's first pass robot 1's chain is
    undetermined (its cross message has not arrived); from the second pass on it must be exact:
    means and covariances against the dense normal equations."""
    g, n, T = Graph(), 2, 6
    x = [[g.add_variable(r, "x", k, n) for k in range(T + 1)] for r in range(2)]
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[0][0]], np.eye(n), b=np.array([[1.0, 2.0]]))
    g.add_batch(fac.LinearTemplate("py", ("x",), (np.array([[0.0, 1.0]]),)), [x[1][0]], np.eye(1), b=np.array([[5.0]]))
    dyn = fac.LinearTemplate("dyn", ("x", "x"), (np.array([[1.0, 0.0], [0.3, 1.0]]), -np.eye(n)))
    g.add_batch(dyn, [(x[r][k], x[r][k + 1]) for r in range(2) for k in range(T)], 10 * np.eye(n),
                b=np.zeros((2 * T, n)))
    cross = fac.LinearTemplate("cross", ("x", "x"), (np.array([[1.0, 0.0]]), np.array([[-1.0, 0.0]])))
    g.add_batch(cross, [(x[1][T], x[0][T])], np.eye(1), b=np.array([[0.5]]))
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    exact, S, o = np.linalg.solve(H, rhs), np.linalg.inv(H), g.offsets
    errors = []
    sol = solve_gbp(g, schedule=schedule, tol=1e-13, max_iters=500,
                    callback=lambda it, mu: errors.append(max_dev(mu, exact)))
    assert sol.converged and max_dev(sol.values, exact) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12
    if schedule == "sweep":
        assert errors[0] > 1.0 and errors[1] < 1e-12  # undetermined first pass, exact second


def test_flood_on_a_tree_does_not_call_roundoff_divergence():
    """A 2-D chain x_{k+1} = A x_k + B u_k (u a leaf with an effort prior), a prior on x_0 only. Early
    on the dynamics' message into x_{k+1} is 0 up to roundoff (x_k has heard nothing yet); a -1e-16
    there was read as an indefinite belief and raised GBPDivergence at iteration 2. Flooding a tree
    is exact: against the dense normal equations."""
    T, n = 5, 2
    g = Graph()
    x = [g.add_variable(0, "x", k, n) for k in range(T + 1)]
    u = [g.add_variable(0, "u", k, 1) for k in range(T)]
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[0]], np.eye(n), b=np.array([[1.0, -1.0]]))
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
    dyn = fac.LinearTemplate("dyn", ("x", "u", "x"), (A, B, -np.eye(n)))
    g.add_batch(dyn, [(x[k], u[k], x[k + 1]) for k in range(T)], 100 * np.eye(n), b=np.zeros((T, n)))
    g.add_batch(fac.LinearTemplate("effort", ("u",), (np.eye(1),)), u, np.eye(1), b=np.ones((T, 1)))
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    for damping in (0.0, 0.5):
        sol = solve_gbp(g, schedule="flood", tol=1e-13, max_iters=500, damping=damping)
        assert sol.converged
        assert max_dev(sol.values, np.linalg.solve(H, rhs)) < 1e-10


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
    ref = solve_gtsam(g2, covariances=False)
    np.testing.assert_allclose(a.values, ref.values, atol=1e-6)
