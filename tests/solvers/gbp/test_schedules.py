"""The schedule contract, every schedule alike (chain under both names, cluster, flood, and distributed:
the chain schedule over a transport), on tiny hand-made graphs against a dense solve; then what is
particular to each schedule."""

import copy

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import api
from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import GBP, solve_gbp, solve_gtsam
from unigbp_bench.solvers.distributed import DistributedGBP

SCHEDULES = ["sweep", "robots", "cluster", "flood", "distributed"]


def max_dev(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def cov_dev(sol_a, sol_b):
    return max(max_dev(ca, cb) for ca, cb in zip(sol_a.cov, sol_b.cov, strict=True))


def team_graph(cross_steps, prior=True, robots=2, T=4, n=2, seed=0):
    """Two robots' chains x_{k+1} = A x_k + B u_k (u a leaf with an effort prior), a prior on each x_0
    (or, ``prior=False``, on robot 0's only), and a linear cross factor x^0_k - x^1_k ~ b at each of
    ``cross_steps``: a tree with one cross step, loopy with more."""
    rng = np.random.default_rng(seed)
    g = Graph()
    x = [[g.add_variable(r, "x", k, n) for k in range(T + 1)] for r in range(robots)]
    u = [[g.add_variable(r, "u", k, 1) for k in range(T)] for r in range(robots)]
    M = rng.normal(size=(n, n))
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[r][0] for r in range(robots if prior else 1)],
                M @ M.T + n * np.eye(n), b=rng.normal(size=(robots if prior else 1, n)))
    A, B = np.array([[1.0, 0.2], [0.0, 1.0]]), np.array([[0.02], [0.2]])
    dyn = fac.LinearTemplate("dyn", ("x", "u", "x"), (A, B, -np.eye(n)))
    g.add_batch(dyn, [(x[r][k], u[r][k], x[r][k + 1]) for r in range(robots) for k in range(T)], 10 * np.eye(n),
                b=np.zeros((robots * T, n)))
    g.add_batch(fac.LinearTemplate("effort", ("u",), (np.eye(1),)), [v for ur in u for v in ur], np.eye(1),
                b=rng.normal(size=(robots * T, 1)))
    if len(cross_steps):
        cross = fac.LinearTemplate("cross", ("x", "x"), (np.eye(n), -np.eye(n)))
        g.add_batch(cross, [(x[0][k], x[1][k]) for k in cross_steps], 2.0 * np.eye(n),
                    b=rng.normal(size=(len(cross_steps), n)))
    return g


def engine(g, schedule, **settings):
    if schedule == "distributed":  # the chain schedule, every external message through the transport
        return DistributedGBP(g, positions=np.zeros((2, 2)), **settings)
    return GBP(g, schedule=schedule, **settings)


def dense(g):
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    return np.linalg.solve(H, rhs), np.linalg.inv(H), g.offsets


def dense_cov_dev(sol, S, o):
    return max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(sol.graph.n_variables))


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_exact_on_a_tree(schedule):
    g = team_graph([2])
    assert g.is_tree()
    exact, S, o = dense(g)
    eng = engine(g, schedule)
    sol = eng.solve(tol=1e-13, max_iters=500)
    assert sol.converged
    assert max_dev(sol.values, exact) < 1e-11
    assert dense_cov_dev(sol, S, o) < 1e-11
    assert eng.covariances_exact() and api.covariances_exact(sol)


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_the_fixed_point_on_a_loopy_graph_is_the_dense_solution(schedule):
    g = team_graph([1, 3])
    assert not g.is_tree()
    exact, _, _ = dense(g)
    sol = engine(g, schedule).solve(tol=1e-13, max_iters=3000, covariances=False)
    assert sol.converged and sol.residual < 1e-10
    assert max_dev(sol.values, exact) < 1e-10


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_covariance_flags_say_whether_they_are_exact(schedule):
    """On a loopy graph only the cluster schedule's covariances are exact; the flag says so, agrees
    with the solution's (``api.covariances_exact``), and an approximate one is really off."""
    g = team_graph([1, 3])
    _, S, o = dense(g)
    eng = engine(g, schedule)
    sol = eng.solve(tol=1e-13, max_iters=3000)
    assert eng.covariances_exact() == (schedule == "cluster") == api.covariances_exact(sol)
    if eng.covariances_exact():
        assert dense_cov_dev(sol, S, o) < 1e-11
    else:
        assert dense_cov_dev(sol, S, o) > 1e-6


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_the_verdict(schedule):
    """Converged means first-order optimal; a graph with an undetermined direction (robot 1 has no
    prior and no link) is never called converged, however long it runs."""
    g = team_graph([1, 3])
    tol = GBP(g).settings.residual_tol
    sol = engine(g, schedule).solve(tol=1e-13, max_iters=3000, covariances=False)
    assert sol.converged and sol.residual <= tol
    free = team_graph([], prior=False)
    sol = engine(free, schedule).solve(tol=1e-13, max_iters=30, covariances=False, raise_on_divergence=False)
    assert not sol.converged and sol.iterations == 30


@pytest.mark.parametrize("schedule", SCHEDULES)
def test_a_warm_start_from_the_solution_converges_at_once_to_it(schedule):
    g = team_graph([1, 3])
    first = engine(g, schedule)
    a = first.solve(tol=1e-12, max_iters=3000, covariances=False)
    again = engine(g, schedule)
    again.warm_start(first, shift=0)
    b = again.solve(tol=1e-12, max_iters=3000, covariances=False)
    assert a.converged and b.converged and b.iterations == 1
    assert max_dev(a.values, b.values) < 1e-12


def test_robots_is_the_sweep_schedule_under_another_name():
    g = team_graph([1, 3])
    a, b = GBP(g, schedule="sweep"), GBP(g, schedule="robots")
    sa, sb = a.solve(tol=1e-12, max_iters=3000), b.solve(tol=1e-12, max_iters=3000)
    assert a.schedule("robots") is a.schedule("sweep")
    assert sa.iterations == sb.iterations and np.array_equal(sa.values, sb.values)
    assert sa.solver == "gbp-sweep" and sb.solver == "gbp-robots"


# --- what is particular to each schedule -----------------------------------------------------------


@pytest.mark.parametrize("mode,extra", [("tracking", 0), ("planning", 2)])
def test_flooding_is_exact_after_diameter_iterations_on_a_chain(mode, extra):
    """One robot, N steps: messages need N factor hops from x_0 to x_N (plus 2 through r in planning)."""
    N = 25
    spec = random_spec(np.random.default_rng(7), robots=1, mode=mode, horizon=N)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec)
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
    ref = solve_gtsam(g, spec=spec)
    sol = solve_gbp(g, schedule="sweep", max_iters=1, tol=1e-300)
    assert sol.iterations == 1
    assert max_dev(sol.values, ref.values) < 1e-9
    assert cov_dev(sol, ref) < 1e-9


@pytest.mark.parametrize("schedule", ["sweep", "cluster"])
def test_one_exact_pass_on_trees(schedule):
    spec = random_spec(np.random.default_rng(9), robots=3, mode="planning", horizon=30)
    g = ub.compile_spec(spec, collisions=False)
    ref = solve_gtsam(g, spec=spec)
    sol = solve_gbp(g, schedule=schedule)
    assert sol.iterations == 1 and sol.converged
    assert max_dev(sol.values, ref.values) < 1e-9
    assert cov_dev(sol, ref) < 1e-9


def test_cluster_covariances_are_exact_on_a_loopy_graph():
    """Robots of one step as one node: a junction tree, so even the loopy graph's variances are exact
    (the per-robot schedule, loopy BP, gets exact means but not exact variances on the same graph)."""
    spec = ub.load_spec("exp3")
    g0 = ub.compile_spec(spec)
    g = g0.linearised(solve_gtsam(g0, spec=spec, covariances=False).values)  # the hinge frozen: linear and loopy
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


def test_a_cluster_solve_without_beliefs_keeps_its_means_and_covariances():
    """``beliefs=False`` skips writing the marginal beliefs (the closed loop reads means); the means and
    GBP.covariance are the same, GTSAM's, and with ``beliefs=True`` the beliefs are those marginals."""
    spec = ub.load_spec("exp3")
    g0 = ub.compile_spec(spec, horizon=20)
    g = g0.linearised(solve_gtsam(g0, spec=spec, covariances=False).values)
    ref = solve_gtsam(g)
    X = g.ids("x").ravel()
    lean, full = GBP(g, schedule="cluster"), GBP(g, schedule="cluster")
    a, b = lean.solve(covariances=False, beliefs=False), full.solve(covariances=False)
    assert a.converged and b.converged
    np.testing.assert_array_equal(a.values, b.values)
    want = np.array([ref.cov[v] for v in X])
    assert max_dev(lean.covariance(X), want) < 1e-8 and max_dev(full.covariance(X), want) < 1e-8
    assert max_dev(np.linalg.inv(full.bel_lam[X]), want) < 1e-8
    assert max_dev(np.linalg.inv(lean.bel_lam[X]), want) > 1e-6, "the lean solve must leave the beliefs alone"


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
    exact, S, o = dense(g)
    errors = []
    sol = solve_gbp(g, schedule=schedule, tol=1e-13, max_iters=500,
                    callback=lambda it, mu: errors.append(max_dev(mu, exact)))
    assert sol.converged and max_dev(sol.values, exact) < 1e-12
    assert dense_cov_dev(sol, S, o) < 1e-12
    if schedule == "sweep":
        assert errors[0] > 1.0 and errors[1] < 1e-12  # undetermined first pass, exact second


def test_flood_on_a_tree_does_not_call_roundoff_divergence():
    """A 2-D chain x_{k+1} = A x_k + B u_k (u a leaf with an effort prior), a prior on x_0 only. Early
    on the dynamics' message into x_{k+1} is 0 up to roundoff (x_k has heard nothing yet), which must
    not be read as an indefinite belief. Flooding a tree is exact: against the dense normal equations."""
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


SWAP = {"name": "swap", "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 8},
        "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0], "safety_radius": 0.5},
        "robots": [{"start": [-0.3, 0.02, 1.0, 0.0], "goal": [1.5, 0.02]},
                   {"start": [0.3, -0.02, -1.0, 0.0], "goal": [-1.5, -0.02]}]}


def energy_hessian(g, values, eps=1e-6):
    """The energy's exact Hessian at ``values``: central differences of its analytic gradient
    (``linearised_system``'s right-hand side is minus the gradient)."""
    H = np.zeros((values.size, values.size))
    for k in range(values.size):
        dv = np.zeros(values.size)
        dv[k] = eps
        H[:, k] = (g.linearised_system(values - dv)[1] - g.linearised_system(values + dv)[1]) / (2 * eps)
    return 0.5 * (H + H.T)


def swap_spec(formulation="paper", horizon=8, radius=0.5, robots=2, sigma_collision=None):
    doc = copy.deepcopy(SWAP)
    doc["model"] = {"formulation": formulation}
    doc["time"]["horizon"] = horizon
    doc["weights"]["safety_radius"] = radius
    if sigma_collision is not None:
        doc["weights"]["sigma_collision"] = sigma_collision
    if robots == 3:
        doc["robots"].append({"start": [0.0, 0.3, 0.0, -1.0], "goal": [0.0, -1.5]})
    return ub.parse_spec(doc, "swap")


def hinges_in_contact(g, *points) -> int:
    """How many collision factors have a residual at one of the flat ``points`` at least."""
    touching = 0
    for b in g.batches:
        if b.name == "collision":
            rho = [b.template.residual([g.gather(x, b.var_ids[:, j]) for j in range(2)]) for x in points]
            touching += int(np.count_nonzero(np.any(np.concatenate(rho, axis=1) != 0.0, axis=1)))
    return touching


#: (case, spec keywords, where one cluster iteration must go): one hinge in contact; gbpplanner's
#: formulation (its intermediate states carry no prior of their own: a node's precision is singular on
#: its own); eleven hinges over eight steps; a start where the energy's Hessian is indefinite (a Newton
#: step has no minimum to go to); three robots (their relative positions at a step are dependent);
#: more hinges in contact than the cap (lowered to 4 for the test).
COORDINATE_CASES = [pytest.param("one hinge", {}, "minimum", id="one hinge"),
                    pytest.param("gbpplanner", {"formulation": "gbpplanner"}, "minimum", id="gbpplanner"),
                    pytest.param("eleven hinges", {"horizon": 16, "radius": 1.0}, "minimum", id="eleven hinges",
                                 marks=pytest.mark.slow),
                    pytest.param("indefinite", {"radius": 0.8}, "minimum", id="indefinite"),
                    pytest.param("three robots", {"robots": 3, "horizon": 12, "radius": 1.0}, "minimum",
                                 id="three robots", marks=pytest.mark.slow),
                    pytest.param("over the cap", {"radius": 0.8}, "gauss-newton", id="over the cap")]


@pytest.mark.parametrize("case, keywords, expected", COORDINATE_CASES)
def test_one_cluster_iteration_lands_on_the_minimum_or_takes_the_gauss_newton_step(case, keywords, expected,
                                                                                   monkeypatch):
    """From a point near a swap's answer (hinges in contact), one cluster iteration, one pass and the
    step in the hinges' coordinates, lands on the exact energy's minimum (relative gradient below 1e-8;
    GTSAM's answer to its own convergence, 1e-6), where the hinges in contact are at most MAX_CONTACTS (the
    Gauss-Newton step alone does not, nor, where the energy's Hessian there is indefinite, would a
    Newton step); above the cap, and with ``newton=False``, it takes the Gauss-Newton step (the dense
    solve of the linearised system)."""
    from unigbp_bench.solvers.gbp import cluster

    if case == "over the cap":
        monkeypatch.setattr(cluster, "MAX_CONTACTS", 4)
    spec = swap_spec(**keywords)
    g = ub.compile_spec(spec)
    answer = solve_gtsam(g, spec=spec, covariances=False).values
    assert hinges_in_contact(g, answer) > 0
    x0 = answer + 0.01 * np.random.default_rng(0).normal(size=answer.size)
    G, rhs = g.linearised_system(x0)
    gauss_newton = np.linalg.solve(G, rhs)
    assert max_dev(x0 + gauss_newton, answer) > 1e-4  # the hinges' nonlinearity matters here
    indefinite = np.linalg.eigvalsh(energy_hessian(g, x0)).min() < 0
    assert indefinite == (case in ("indefinite", "over the cap", "three robots")), case
    contacts = hinges_in_contact(g, x0, x0 + gauss_newton)
    assert (contacts <= cluster.MAX_CONTACTS) == (expected == "minimum"), (case, contacts)
    for on in (True, False):
        eng = GBP(g, schedule="cluster", newton=on)
        eng.relinearise_at(eng.reduced.padded(x0))
        eng.iterate_cluster()
        eng.reduced.recover_leaf_means(eng.means)
        got = eng.reduced.flat(eng.means)
        if on and expected == "minimum":
            eng.relinearise_at(eng.means.copy())
            assert eng.residual() <= 1e-8, case  # first-order optimal: the energy's relative gradient
            assert max_dev(got, answer) < 1e-6, case
        else:
            assert max_dev(got - x0, gauss_newton) < 1e-7 * max(1.0, np.abs(gauss_newton).max()), (case, on)


def test_an_accepted_coordinate_step_never_raises_the_energy(monkeypatch):
    """Far from the answer (0.5 m of noise on every value), every coordinate step that is taken lowers
    the exact energy: its point is the model's minimum at the coordinates the inner iteration reached,
    and it starts from the coordinates of the linearisation point or of the pass's minimum."""
    from unigbp_bench.solvers.gbp import cluster

    taken = []
    step = cluster.ClusterSchedule.coordinate_step

    def spy(self, x):
        taken.append(step(self, x))
        return taken[-1]

    monkeypatch.setattr(cluster.ClusterSchedule, "coordinate_step", spy)
    spec = swap_spec(radius=1.0, sigma_collision=1e-3)
    g = ub.compile_spec(spec)
    answer = solve_gtsam(g, spec=spec, covariances=False).values
    accepted = 0
    for seed in range(40):
        x0 = answer + 0.5 * np.random.default_rng(seed).normal(size=answer.size)
        eng = GBP(g, schedule="cluster")
        start = eng.reduced.padded(x0)
        eng.relinearise_at(start.copy())
        taken.clear()
        eng.iterate_cluster()
        if taken == [True]:
            accepted += 1
            assert eng.energy(eng.means) <= eng.energy(start), seed
    assert accepted >= 20  # most are taken


def test_a_solve_stops_trying_coordinate_steps_that_find_no_minimum(monkeypatch):
    """With stiff hinges (sigma_collision 1e-4) the inner problem is nearly flat in some directions and
    its Newton iteration often finds no minimum in its steps; after GIVE_UP such failures in a row the
    solve takes Gauss-Newton steps, and reaches the Gauss-Newton answer."""
    from unigbp_bench import hinge
    from unigbp_bench.solvers.gbp import cluster

    outcomes = []
    inner = hinge.minimise

    def spy(*args):
        outcomes.append(inner(*args)[1])
        return inner(*args)

    monkeypatch.setattr(hinge, "minimise", spy)
    g = ub.compile_spec(swap_spec(radius=1.0, sigma_collision=1e-4))
    sol = solve_gbp(g, schedule="cluster", covariances=False, max_iters=300)
    failed = outcomes.count(False)
    assert 0 < failed <= cluster.GIVE_UP and not outcomes[-1]  # tried, failed twice, then stopped trying
    gn = solve_gbp(g, schedule="cluster", newton=False, covariances=False, max_iters=300)
    assert sol.converged and gn.converged and sol.residual < 1e-8
    assert max_dev(sol.values, gn.values) < 1e-6


@pytest.mark.parametrize("formulation", ["paper", "gbpplanner"])
def test_cluster_newton_reaches_the_same_minimum_in_fewer_iterations(formulation):
    spec = swap_spec(formulation)
    g = ub.compile_spec(spec)
    newton = solve_gbp(g, schedule="cluster", covariances=False)
    gauss_newton = solve_gbp(g, schedule="cluster", newton=False, covariances=False)
    assert newton.converged and gauss_newton.converged
    assert max_dev(newton.values, gauss_newton.values) < 1e-7
    assert max_dev(newton.values, solve_gtsam(g, spec=spec, covariances=False).values) < 1e-7
    assert newton.iterations < gauss_newton.iterations


def test_cluster_next_step_is_the_gauss_newton_step_of_the_last_pass():
    """``next_step(grad)`` is max |G^-1 grad| with the last pass's factor: given the gradient at the
    pass's own linearisation point it is the size of the Gauss-Newton step that pass took."""
    spec = swap_spec()
    g = ub.compile_spec(spec)
    answer = solve_gbp(g, schedule="cluster", covariances=False)
    x0 = answer.values + 0.01 * np.random.default_rng(1).normal(size=answer.values.size)
    eng = GBP(g, schedule="cluster", newton=False)
    x = eng.reduced.padded(x0)
    eng.relinearise_at(x)
    eng.iterate_cluster()
    free = ~eng.reduced.is_leaf[:, None] & eng.reduced.active
    gn = float(np.abs(eng.means - x)[free].max())
    assert gn > 1e-4  # a real step
    assert abs(eng.schedule("cluster").next_step(eng.gradient(x)[0]) - gn) < 1e-9 * gn


def test_a_cluster_solve_stops_where_the_next_step_would_be_below_tol():
    """The cluster schedule stops at the first accepted point whose residual and predicted next step are
    below tolerance, without a confirming pass: one more iteration from its answer moves no mean by
    tol or more, and the answer is GTSAM's."""
    spec = swap_spec()
    g = ub.compile_spec(spec)
    tol = 1e-9
    eng = GBP(g, schedule="cluster")
    sol = eng.solve(covariances=False, tol=tol)
    assert sol.converged and sol.residual <= eng.settings.residual_tol
    assert sol.min_distance() < spec.weights.safety_radius  # hinges active: a nonlinear solve
    again = eng.solve(covariances=False, tol=tol)
    assert again.converged and again.iterations == 1
    assert max_dev(again.values, sol.values) < tol
    ref = solve_gtsam(g, spec=spec)
    assert max_dev(sol.values, ref.values) < 1e-6


def test_a_second_exchange_reads_the_first_exchanges_messages_in_its_beliefs():
    """Two exchanges per iteration of the chain schedule: the second's beliefs are the chain pass's plus
    every change the first made to the cross messages (summed here over every slot by ``np.add.at``),
    though only the hinges that can say something sent (exp3: some hinges out of contact)."""
    from unigbp_bench.solvers.gbp.schedules import LocalExchange

    calls = []

    class Twice(LocalExchange):
        exchanges = 2

        def exchange(self, eb, settings, sel=slice(None)):
            st = self.state
            before = (st.bel_eta.copy(), st.bel_lam.copy(), st.msg_eta.copy(), st.msg_lam.copy())
            super().exchange(eb, settings, sel)
            calls.append((eb, *before, st.msg_eta.copy(), st.msg_lam.copy()))

    eng = GBP(ub.compile_spec(ub.load_spec("exp3")), schedule="sweep", exchange=lambda r, st: Twice(st))
    assert len(eng.cross) == 1 and eng.cross[0].silent().any() and not eng.cross[0].silent().all()
    eng.solve(max_iters=3, tol=0.0, covariances=False, raise_on_divergence=False)
    assert len(calls) == 6
    for first, second in zip(calls[::2], calls[1::2], strict=True):
        eb, bel_eta, bel_lam, eta0, lam0, eta1, lam1 = first
        np.add.at(bel_eta, eb.ids.ravel(), (eta1 - eta0)[eb.slots.ravel()])
        np.add.at(bel_lam, eb.ids.ravel(), (lam1 - lam0)[eb.slots.ravel()])
        assert np.abs(eta1 - eta0).max() > 0  # the first exchange changed messages
        assert max_dev(second[1], bel_eta) <= 1e-12 * np.abs(bel_eta).max()
        assert max_dev(second[2], bel_lam) <= 1e-12 * np.abs(bel_lam).max()
