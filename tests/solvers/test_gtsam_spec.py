"""The independent GTSAM compilation (spec -> GTSAM's own factors) against GBP on the IR, and the
mutation tests: a small change to one in-house template (or its compile step) must make the two
disagree, because the GTSAM side does not run that code."""

import dataclasses

import gtsam
import numpy as np
import pytest
from gtsam.utils.numerical_derivative import numericalDerivative21, numericalDerivative22

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench import graph as ir
from unigbp_bench.randspec import random_spec
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers import gtsam_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import SolverError, solve_gtsam_ir
from unigbp_bench.studies import verify

TOL = verify.TOL  # T0's tolerance


# --------------------------------------------------------------------------------------------
# the hinge, against GTSAM's numerical derivatives
# --------------------------------------------------------------------------------------------


def _pairs(rng, P=40, radius=1.32):
    pi = rng.uniform(-1, 1, (P, 4))
    pj = pi + np.column_stack([rng.uniform(-1.6, 1.6, (P, 2)), rng.normal(size=(P, 2))])
    return pi, pj


def test_hinge_jacobians_match_gtsam_numerical_derivative(rng):
    radius = 1.32
    pi, pj = _pairs(rng)
    h, g = gtsam_spec.hinge(pi[:, :2], pj[:, :2], radius)
    d = np.linalg.norm(pi[:, :2] - pj[:, :2], axis=1)
    np.testing.assert_allclose(h, np.maximum(0.0, 1.0 - d / radius), rtol=0, atol=1e-15)
    active = 0
    for p in range(len(pi)):
        if abs(d[p] - radius) < 1e-4:
            continue  # the kink: no derivative
        f = lambda a, b: gtsam_spec.hinge(a[None, :2], b[None, :2], radius)[0]  # noqa: E731
        Ji = numericalDerivative21(f, pi[p], pj[p], 1e-6)
        Jj = numericalDerivative22(f, pi[p], pj[p], 1e-6)
        np.testing.assert_allclose(Ji[0, :2], g[p], atol=1e-8)
        np.testing.assert_allclose(Jj[0, :2], -g[p], atol=1e-8)
        np.testing.assert_allclose(Ji[0, 2:], 0.0, atol=1e-12)
        active += d[p] < radius
    assert active >= 5


def test_hinge_factor_linearises_to_the_whitened_numerical_derivative(rng):
    n, radius, sigma = 4, 1.32, 0.01
    pi, pj = _pairs(rng, P=10)
    for p in range(len(pi)):
        f = gtsam_spec.hinge_factor(1, 2, n, radius, sigma)
        vals = gtsam.Values()
        vals.insert(1, pi[p])
        vals.insert(2, pj[p])
        A, b = f.linearize(vals).jacobian()
        h = gtsam_spec.hinge(pi[p][None, :2], pj[p][None, :2], radius)[0]
        np.testing.assert_allclose(b, -h / sigma, atol=1e-12)
        if abs(np.linalg.norm(pi[p, :2] - pj[p, :2]) - radius) > 1e-4:
            fn = lambda a, c: gtsam_spec.hinge(a[None, :2], c[None, :2], radius)[0]  # noqa: E731
            num = np.hstack([numericalDerivative21(fn, pi[p], pj[p], 1e-6),
                             numericalDerivative22(fn, pi[p], pj[p], 1e-6)])
            np.testing.assert_allclose(A, num / sigma, atol=1e-5)
        assert np.isclose(f.error(vals), 0.5 * (h[0] / sigma) ** 2, rtol=1e-12)


def test_hinge_at_coincident_positions_pushes_along_plus_x():
    h, g = gtsam_spec.hinge(np.zeros((1, 2)), np.zeros((1, 2)), 2.0)
    assert h[0] == 1.0
    np.testing.assert_array_equal(g, [[-0.5, 0.0]])  # dh/dp_i = -(+x) / r*: h falls as robot i moves along +x


def test_the_energy_is_gtsams_error_with_the_hinges(swap_spec):
    spec = ub.load_spec(swap_spec(12))
    z = np.random.default_rng(3).normal(size=(2, 13, 4))
    mask = np.zeros((2, 13), bool)
    mask[:, ::4] = True
    sg = gtsam_spec.compile_window(spec, measurements={"z": z, "mask": mask})
    fg = gtsam.NonlinearFactorGraph(sg.graph)
    for a, b in sg.hinge_keys:
        fg.add(gtsam_spec.hinge_factor(int(a), int(b), sg.n, sg.radius, sg.sigma_collision))
    lin = sg.graph.linearize(gtsam_spec._zeros(sg))
    energy = gtsam_spec._Energy(sg, lin)
    x = sg.flat(sg.initial) + np.random.default_rng(4).normal(scale=0.3, size=int(sg.offsets[-1]))
    vals = gtsam.Values()
    for i, k in enumerate(sg.order):
        vals.insert(int(k), x[sg.offsets[i]:sg.offsets[i + 1]])
    assert np.isclose(energy(x), fg.error(vals), rtol=1e-12)
    # and the IR's energy of the same window at the same values (matched by (robot, kind, step))
    g = ub.compile_spec(spec, measurements={"z": z, "mask": mask})
    pos = gtsam_spec._ir_positions(g, sg)
    x_ir = np.concatenate([x[sg.offsets[p]:sg.offsets[p + 1]] for p in pos])
    assert np.isclose(g.energy(x_ir), energy(x), rtol=1e-12)


def test_gauss_newton_optimizer_alone_does_not_converge_on_exp2():
    """Why the hinge path keeps a hand-written backtracking loop: GTSAM's GaussNewtonOptimizer (full
    steps) on the same factors, hinges as CustomFactors, does not settle on exp2."""
    sg = gtsam_spec.compile_window(ub.load_spec("exp2"))
    fg = gtsam.NonlinearFactorGraph(sg.graph)
    for a, b in sg.hinge_keys:
        fg.add(gtsam_spec.hinge_factor(int(a), int(b), sg.n, sg.radius, sg.sigma_collision))
    params = gtsam.GaussNewtonParams()
    params.setMaxIterations(60)
    params.setRelativeErrorTol(0.0)
    params.setAbsoluteErrorTol(0.0)
    params.setErrorTol(0.0)
    gn = sg.flat(gtsam.GaussNewtonOptimizer(fg, sg.initial, params).optimize())
    spec = ub.load_spec("exp2")
    g = ub.compile_spec(spec)
    ours = gtsam_spec.solve_window(g, spec=spec, covariances=False)
    assert ours.converged
    pos = gtsam_spec._ir_positions(g, sg)
    gn_ir = np.concatenate([gn[sg.offsets[p]:sg.offsets[p + 1]] for p in pos])
    assert g.energy(gn_ir) > g.energy(ours.values) + 1e-3


# --------------------------------------------------------------------------------------------
# GBP (IR) == independent GTSAM
# --------------------------------------------------------------------------------------------


def _check(spec, covariances=True, **window):
    d = verify.backend_deviation(spec, covariances=covariances, **window)
    assert d["gtsam"].solver == "gtsam" and d["gtsam"].converged and d["gbp"].converged
    assert d["means"] < TOL
    if covariances:
        assert d["covariances"] < TOL
    return d


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp3"])
def test_shipped_specs_agree_without_collisions(name):
    _check(dataclasses.replace(ub.load_spec(name), horizon=30, collisions=False))


def test_swap_with_active_hinges_agrees_frozen_at_the_independent_map():
    d = _check(verify.SWAP, covariances=False)
    xs = d["gtsam"].stack("x")[:, :, :2]
    assert np.min(np.linalg.norm(xs[0] - xs[1], axis=1)) < verify.SWAP.weights.safety_radius  # hinges active


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_shipped_collision_specs_agree_frozen_at_the_independent_map(name):
    _check(ub.load_spec(name), covariances=False)


def _window(spec, rng, period, known):
    R, N = spec.n_robots, spec.horizon
    z = rng.normal(size=(R, N + 1, spec.m_y))
    mask = np.zeros((R, N + 1), bool)
    mask[:, ::period] = True
    w = {"measurements": {"z": z, "mask": mask}}
    if known:
        w.update(known_inputs=rng.normal(scale=0.3, size=(R, N, spec.m)), objective=False)
    else:
        w["start_cov"] = np.broadcast_to(0.02 * np.eye(spec.n), (R, spec.n, spec.n)).copy()
    return w


@pytest.mark.parametrize("seed", range(6))
def test_random_specs_agree(seed):
    rng = np.random.default_rng(100 + seed)
    mode = ("tracking", "planning")[seed % 2]
    spec = random_spec(rng, robots=1 + seed % 3, mode=mode, horizon=int(rng.integers(6, 14)),
                       full_weights=bool(seed % 2))
    if seed % 3 == 2:
        spec = verify.position_sensor(spec)
    _check(spec)
    _check(spec, **_window(spec, rng, period=1 + seed % 3, known=False))
    _check(spec, **_window(spec, rng, period=2, known=True))


def test_hard_dynamics_and_collision_pairs_and_t0():
    spec = random_spec(np.random.default_rng(9), robots=1, mode="tracking", horizon=10)
    g = ub.compile_spec(spec)
    a, b = ub.solve(g, spec=spec, solver="gtsam", hard_dynamics=True), solve_gtsam_ir(g, hard_dynamics=True)
    assert a.solver == "gtsam-hard" and b.solver == "gtsam-ir-hard"
    np.testing.assert_allclose(a.values, b.values, atol=1e-9)
    x, u = a.stack("x")[0], a.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-10)
    sw = verify.SWAP
    pairs = np.array([[0, 1, k] for k in range(5, 15)])
    d = verify.backend_deviation(sw, collision_pairs=pairs)
    assert d["means"] < TOL and len(gtsam_spec.compile_window(sw, collision_pairs=pairs).hinge_keys) == 10


def test_hard_dynamics_with_hinges_match_the_ir_path():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    a = ub.solve(g, spec=spec, solver="gtsam", hard_dynamics=True, covariances=False)
    b = solve_gtsam_ir(g, hard_dynamics=True, covariances=False)
    assert a.converged and b.converged
    np.testing.assert_allclose(a.values, b.values, atol=1e-8)
    x, u = a.stack("x")[0], a.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ verify.SWAP.A_d.T + u @ verify.SWAP.B_d.T, atol=1e-12)


def test_lm_reaches_the_same_minimum_as_the_gauss_newton_loop():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    gn = gtsam_spec.solve_window(g, spec=spec, covariances=False)
    lm = gtsam_spec.solve_window(g, GTSAMSettings(method="lm", max_iters=100), spec=spec, covariances=False)
    assert gn.converged and lm.final_change < 1e-7  # LM stops near it (its step bound), as on the IR
    np.testing.assert_allclose(lm.values, gn.values, atol=1e-7)
    assert np.isclose(g.energy(lm.values), g.energy(gn.values), rtol=1e-12)


def test_api_falls_back_to_the_ir_for_graphs_without_a_window():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    assert ub.solve(g, spec=spec, solver="gtsam", covariances=False).solver == "gtsam"
    assert ub.solve(g, solver="gtsam-ir", covariances=False).solver == "gtsam-ir"
    frozen = g.linearised(g.init)
    assert frozen.layout.window is None and ub.solve(frozen, solver="gtsam", covariances=False).solver == "gtsam-ir"
    with pytest.raises(ValueError, match="gtsam-ir"):
        gtsam_spec.solve_window(frozen, spec=spec)
    paper = verify.paper_eq25_graph(dataclasses.replace(ub.load_spec("exp1"), horizon=5))
    assert ub.solve(paper, solver="gtsam", covariances=False).solver == "gtsam-ir"


def test_a_graph_changed_after_compiling_is_refused():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    g = ub.compile_spec(spec)
    g.add_variable(0, "y", 3, 4)
    with pytest.raises(SolverError, match="independent compilation"):
        gtsam_spec.solve_window(g, spec=spec)


def test_a_factor_added_after_compiling_is_refused():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    g = ub.compile_spec(spec)
    g.add_batch(fac.effort(spec.m), [g.id(0, "u", 0)], np.eye(spec.m), b=np.ones((1, spec.m)))
    with pytest.raises(SolverError, match="factors"):
        gtsam_spec.solve_window(g, spec=spec)


def test_solve_spec_gtsam_takes_the_window_as_keywords():
    from unigbp_bench.solvers import solve_spec_gtsam

    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=8)
    starts = np.array([r.start for r in spec.robots]) + 0.1
    g = ub.compile_spec(spec, t0=1.5, starts=starts)
    sol = solve_spec_gtsam(spec, g, t0=1.5, starts=starts, covariances=False)
    np.testing.assert_allclose(sol.values, solve_gbp(g, covariances=False, tol=1e-12).values, atol=TOL)
    assert np.abs(solve_spec_gtsam(spec, g, covariances=False).values - sol.values).max() > 1e-3  # another window


def test_the_window_is_a_copy_of_the_callers_arrays():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=5)
    starts = np.array([r.start for r in spec.robots])
    g = ub.compile_spec(spec, starts=starts)
    starts[:] = 99.0
    np.testing.assert_allclose(gtsam_spec.solve_window(g, spec=spec, covariances=False).values,
                               solve_gbp(g, covariances=False, tol=1e-12).values, atol=TOL)


# --------------------------------------------------------------------------------------------
# mutation tests: one template (or compile step) changed, in this process only
# --------------------------------------------------------------------------------------------


def _unary_scaled(name, kind, s=1.01):
    return lambda dim, *a: fac.LinearTemplate(name, (kind,), (s * np.eye(dim),))


def _measure_case():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=12)
    return spec, _window(spec, np.random.default_rng(1), period=2, known=False)


def _known_case():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=12)
    return spec, _window(spec, np.random.default_rng(2), period=1, known=True)


def _tracking_case():
    return dataclasses.replace(ub.load_spec("exp1"), horizon=12), {}


def _planning_case():
    return dataclasses.replace(ub.load_spec("exp2"), horizon=12, collisions=False), {}


def _swap_case():
    return verify.SWAP, {}


def _gbpplanner_case():
    return dataclasses.replace(verify.GBP_SWAP, collisions=False), {}


def _gbpplanner_hinge_case():
    """The gbpplanner swap (robot radius 0.5 m: d_s = 2.2 r = 1.1 m, not r* = 1.32 m)."""
    return verify.GBP_SWAP, {}


class _SlowClock(fac.ConstantVelocity):
    """Constant-velocity dynamics whose transition uses 1.01 dt: inconsistent on purpose."""

    def transition(self, dt):
        return super().transition(1.01 * np.asarray(dt))


def _horizon_shifted(spec, starts, horizon):
    return _ORIGINAL_HORIZON(spec, starts, horizon) + np.array([0.01, 0.0, 0.0, 0.0])


def _seed_shifted(spec, robot, t0=0.0, start=None, horizon=None):
    return _ORIGINAL_SEED(spec, robot, t0, start, horizon) + np.array([0.01, 0.0, 0.0, 0.0])


class _HalfJacobian(fac.Collision):
    """The hinge with its Jacobians halved (residual unchanged): inconsistent on purpose."""

    def jacobians(self, xs, params=None):
        return [0.5 * J for J in super().jacobians(xs, params)]


_ORIGINAL_SEED = ir.seed_trajectory
_ORIGINAL_HORIZON = ir.seeds.horizon_targets
_ORIGINAL_CV = fac.cv_precision
_ORIG = {name: getattr(fac, name) for name in ("dynamics", "dynamics_known_input", "measurement", "Collision")}

#: mutant -> (what is patched, the replacement, the case that uses it)
MUTANTS = {
    "start J = 1.01 I": (fac, "start", _unary_scaled("start", "x"), _tracking_case),
    "dynamics B_d x 1.02": (fac, "dynamics", lambda A, B: _ORIG["dynamics"](A, 1.02 * B), _tracking_case),
    "dynamics_known_input A_d x (1 + 1e-3)": (fac, "dynamics_known_input",
                                              lambda A: _ORIG["dynamics_known_input"](A * 1.001), _known_case),
    "effort J = 1.01 I": (fac, "effort", _unary_scaled("effort", "u"), _tracking_case),
    "tracking J = 1.01 I": (fac, "tracking", _unary_scaled("tracking", "x"), _tracking_case),
    "plan_tracking J_r = -1.01 I": (fac, "plan_tracking", lambda n: fac.LinearTemplate(
        "plan_tracking", ("x", "r"), (np.eye(n), -1.01 * np.eye(n))), _planning_case),
    "reference_prior J = 1.01 I": (fac, "reference_prior", _unary_scaled("reference_prior", "r"), _planning_case),
    "sensor_prior J = 1.01 I": (fac, "sensor_prior", _unary_scaled("sensor_prior", "y"), _measure_case),
    "measurement C x 1.01": (fac, "measurement", lambda n, C=None: _ORIG["measurement"](
        n, 1.01 * (np.eye(n) if C is None else C)), _measure_case),
    "collision radius 1.1 r*": (fac, "Collision", lambda n, radius: _ORIG["Collision"](n, 1.1 * radius), _swap_case),
    "collision Jacobian x 0.5": (fac, "Collision", _HalfJacobian, _swap_case),
    "compile step: seed + 1 cm in x": (ir.seeds, "seed_trajectory", _seed_shifted, _planning_case),
    "constant_velocity precision 4/dt -> 4.4/dt": (fac, "cv_precision", lambda dt, s, q=2: _ORIGINAL_CV(dt, s, q) * (
        1 + 0.1 * np.kron([[0, 0], [0, 1]], np.eye(2))), _gbpplanner_case),
    "constant_velocity F with 1.01 dt": (fac, "ConstantVelocity", _SlowClock, _gbpplanner_case),
    "horizon_prior J = 1.01 I": (fac, "horizon_prior", _unary_scaled("horizon_prior", "x"), _gbpplanner_case),
    "compile step: horizon target + 1 cm in x": (ir.seeds, "horizon_targets", _horizon_shifted, _gbpplanner_case),
    "hinge distance r* instead of 2.2 r": (ub.spec.Spec, "hinge_distance", lambda self: self.weights.safety_radius,
                                           _gbpplanner_hinge_case),
}


def mutation_deviation(mutant: str, monkeypatch) -> float:
    """max |GBP - independent GTSAM| on the mutant's case, with the mutant in place."""
    module, attr, new, case = MUTANTS[mutant]
    spec, window = case()
    monkeypatch.setattr(module, attr, new)
    try:
        return verify.backend_deviation(spec, **window)["means"]
    finally:
        monkeypatch.undo()


@pytest.mark.parametrize("mutant", list(MUTANTS))
def test_every_template_mutant_is_detected(mutant, monkeypatch):
    spec, window = MUTANTS[mutant][3]()
    assert verify.backend_deviation(spec, **window)["means"] < TOL  # unmutated: they agree
    assert mutation_deviation(mutant, monkeypatch) > 100 * TOL


@pytest.mark.parametrize("mutant", [m for m in MUTANTS if not m.startswith("collision")])
def test_verify_t0_flags_every_mutant(mutant, monkeypatch):
    module, attr, new, _case = MUTANTS[mutant]
    cases = verify.Cases(0, horizon=12)
    monkeypatch.setattr(module, attr, new)
    claims = {c.id: c for c in verify.t0_claims(cases)}
    assert not claims["T0-means"].ok and claims["T0-means"].max_abs_deviation > 100 * TOL


@pytest.mark.parametrize("mutant", [m for m in MUTANTS if m.startswith("collision")])
def test_verify_t0_flags_the_collision_mutants(mutant, monkeypatch):
    module, attr, new, _case = MUTANTS[mutant]
    cases = verify.Cases(0, horizon=12)
    assert {c.id: c for c in verify.t0_claims(cases)}["T0-means"].ok
    monkeypatch.setattr(module, attr, new)
    claims = {c.id: c for c in verify.t0_claims(cases)}
    worst = claims["T0-means"].detail["max_abs_deviation_per_case"]
    assert not claims["T0-means"].ok and worst["swap-frozen-hinge/sweep-vs-independent-map"] > 100 * TOL


# --------------------------------------------------------------------------------------------
# repeated windows: the kept WindowCache and the warm start, against a fresh compile
# --------------------------------------------------------------------------------------------


def _receding(spec, horizon, steps, t_first=0.0, drift=0.05):
    """A receding window retargeted in place: the IR graph, and the window arguments of each step. The
    starts follow the robots' references (drift = None), or the spec's starts moved by ``drift``."""
    def starts_at(t, s):
        if drift is None:
            return np.array([r.reference(np.array([t]))[0] for r in spec.robots], dtype=np.float64)
        base = np.array([r.start for r in spec.robots], dtype=np.float64)
        return base + s * drift * np.sin(np.arange(base.size)).reshape(base.shape)

    g = ub.compile_spec(spec, horizon=horizon, t0=t_first, starts=starts_at(t_first, 0))
    for s in range(steps):
        t0 = t_first + s * spec.dt
        starts = starts_at(t0, s)
        if s:
            ir.retarget(g, spec, t0=t0, starts=starts)
        yield g, {"t0": t0, "starts": starts}


def _active_hinges(sol, spec):
    x = sol.stack("x")[:, :, :2]
    return int(np.sum(np.linalg.norm(x[0] - x[1], axis=1) < spec.weights.safety_radius))


def _fresh(spec, g, window, **kw):
    """The reference: a fresh compile_window of the same window and the loop on it (optimize)."""
    sg = gtsam_spec.compile_window(spec, horizon=g.layout.horizon, **window)
    res = gtsam_spec.optimize(sg, GTSAMSettings(**kw))
    idx = gtsam_spec._ir_index(sg, gtsam_spec._ir_positions(g, sg))
    return res.flat[idx], res.iterations, sg


@pytest.mark.parametrize("case", ["exp2", "exp3", "random"])
def test_kept_cache_equals_a_fresh_compile_on_retargeted_windows(case):
    if case == "random":
        spec = random_spec(np.random.default_rng(7), robots=3, mode="planning", horizon=15, collisions=True)
        windows, horizon = 4, 15
    else:
        from unigbp_bench.control import run_references

        spec, windows, horizon = run_references(ub.load_spec(case)), 3, 50
        gtsam_spec._CACHES.clear()
    t_first = {"exp2": 11.0, "exp3": 4.0}.get(case, 0.0)  # where exp2's / exp3's hinges are active
    drift = 0.05 if case == "random" else None
    for s, (g, window) in enumerate(_receding(spec, horizon, windows, t_first=t_first, drift=drift)):
        tight = {"tol": 1e-12, "max_iters": 2000}  # GN converges linearly at active hinges: to its floor
        sol = gtsam_spec.solve_window(g, GTSAMSettings(**tight), spec=spec, covariances=False)
        assert case == "random" or _active_hinges(sol, spec) >= 1
        ref, iters, sg = _fresh(spec, g, window, **tight)
        assert sol.converged
        # the same system, eliminated in another order (the states last): the same answer
        np.testing.assert_allclose(sol.values, ref, rtol=0, atol=1e-8)  # inputs: ~1e-9 of a few m/s²
        assert abs(g.energy(sol.values) - g.energy(ref)) <= 1e-12 * g.energy(ref)
        wc = gtsam_spec.window_cache(spec, horizon=horizon, **window)
        assert not wc.fresh or s == 0  # one cache for every window of the run
        # the same linear system as the fresh compile: GTSAM's augmented Hessian of the linear factors
        fg = gtsam.NonlinearFactorGraph()
        f = wc.layout._frame
        hard = []
        gtsam_spec._window_factors(f, fg, hard, start_cov=None, measurements=None, known_inputs=None,
                                   **{k: window[k] for k in ("t0", "starts")})
        ours = gtsam.GaussianFactorGraph()
        ours.push_back(wc.fixed)
        ours.push_back(fg.linearize(f.zero))
        fresh = sg.graph.linearize(gtsam_spec._zeros(sg))
        order = gtsam.Ordering()
        for k in sg.key_list:
            order.push_back(k)
        np.testing.assert_allclose(ours.augmentedHessian(order), fresh.augmentedHessian(order), rtol=1e-13,
                                   atol=1e-9)
    assert case == "random" or gtsam_spec.window_cache(spec, horizon=horizon, **window).fresh is False


def test_the_cache_is_gtsam_ir_and_dense_gauss_newton_on_the_swap(dense_gauss_newton):
    spec = verify.SWAP
    for g, _window in _receding(spec, 20, 3, drift=0.02):
        sol = gtsam_spec.solve_window(g, spec=spec, covariances=False)
        ir_sol = solve_gtsam_ir(g, covariances=False, initial=sol.values)  # the IR path, from our answer
        np.testing.assert_allclose(ir_sol.values, sol.values, atol=1e-8)
        x = dense_gauss_newton(g, sol.values)  # stays there: a stationary point of the IR's energy
        np.testing.assert_allclose(x, sol.values, atol=1e-8)


@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_warm_start_reaches_the_cold_answer(name):
    """A receding planner whose robots follow its plan: each window starts at the previous plan's x_1,
    and Gauss-Newton at the previous answer moved one step (graph.shift_values). The same minimum as
    from the spec's seed (a fresh compile's loop). Iterations: the same (2: one step and the check) on
    windows without active hinges; with them Gauss-Newton converges linearly (the hinge's curvature is
    not in its model) and the start changes the count by a few either way."""
    from unigbp_bench.control import run_references

    spec = run_references(ub.load_spec(name))
    t = 10.0 if name == "exp2" else 3.5  # into the robots' closest approach: hinges become active
    starts = np.array([r.reference(np.array([t]))[0] for r in spec.robots], dtype=np.float64)
    g = ub.compile_spec(spec, horizon=50, t0=t, starts=starts)
    prev, active = None, []
    for s in range(8):
        window = {"t0": t + s * spec.dt, "starts": starts}
        if s:
            ir.retarget(g, spec, **window)
        cold, cold_iters, _ = _fresh(spec, g, window)
        initial = None if prev is None else ir.shift_values(g, prev.values, 1)
        warm = ub.solve(g, spec=spec, solver="gtsam", covariances=False, initial=initial)
        assert warm.converged
        assert abs(g.energy(warm.values) - g.energy(cold)) <= 1e-10 * max(1.0, g.energy(cold))
        np.testing.assert_allclose(warm.values, cold, atol=1e-6)  # GN's own accuracy at active hinges
        active.append(_active_hinges(warm, spec))
        if prev is not None and active[-1] == active[-2] == 0:
            assert warm.iterations <= cold_iters
        prev, starts = warm, warm.stack("x")[:, 1]
    assert max(active) >= 1 and min(active) == 0


@pytest.mark.slow
def test_warm_start_saves_iterations_over_a_closed_loop_approach():
    """exp3's modular closed loop through the robots' closest approach and their parting (control
    steps 40-90, the Kalman filter's estimates as starts): warm-started from the previous plan, fewer
    Gauss-Newton iterations in all than from the seed, at the same minima (measured: 1098 against 1216;
    the approach alone, steps 25-65, costs more warm, 904 against 876: see the test above)."""
    from unigbp_bench.control import run_controller, run_references
    from unigbp_bench.studies.experiments import STUDIES

    base = ub.load_spec("exp3")
    run = run_controller(dataclasses.replace(base, duration=9.0), "modular", STUDIES["exp3"]["settings"], seed=0)
    spec = run_references(base)
    g, prev, warm_total, cold_total = None, None, 0, 0
    for k in range(40, 90):
        window = {"t0": k * spec.dt, "starts": run.x_est[:, k]}
        if g is None:
            g = ub.compile_spec(spec, horizon=50, **window)
        else:
            ir.retarget(g, spec, **window)
        cold = gtsam_spec.solve_window(g, spec=spec, covariances=False)
        warm = gtsam_spec.solve_window(g, spec=spec, covariances=False,
                                       initial=None if prev is None else ir.shift_values(g, prev.values, 1))
        e_cold = g.energy(cold.values)
        assert warm.converged and abs(g.energy(warm.values) - e_cold) <= 1e-10 * max(1.0, e_cold)
        warm_total, cold_total, prev = warm_total + warm.iterations, cold_total + cold.iterations, warm
    assert warm_total < cold_total


def test_initial_is_checked_and_only_for_gtsam():
    spec = verify.SWAP
    g = ub.compile_spec(spec)
    with pytest.raises(ValueError, match="initial"):
        gtsam_spec.solve_window(g, spec=spec, initial=np.zeros(3))
    with pytest.raises(ValueError, match="initial"):
        ub.solve(g, spec=spec, solver="gtsam", initial=np.full(g.offsets[-1], np.nan))
    with pytest.raises(ValueError, match="GTSAM"):
        ub.solve(g, solver="gbp", initial=g.init)
    ref = gtsam_spec.solve_window(g, spec=spec, covariances=False, cache=False)
    again = ub.solve(g, spec=spec, solver="gtsam", covariances=False,
                     initial=ref.values)  # at the answer: one pass + check
    assert again.iterations <= 2 and np.abs(again.values - ref.values).max() < 1e-8
    lin_spec = dataclasses.replace(ub.load_spec("exp1"), horizon=6)
    lin = ub.compile_spec(lin_spec)  # linear: any start
    a = ub.solve(lin, spec=lin_spec, solver="gtsam", covariances=False)
    b = ub.solve(lin, spec=lin_spec, solver="gtsam", covariances=False, initial=np.ones(lin.offsets[-1]))
    np.testing.assert_allclose(a.values, b.values, atol=1e-10)


def test_shift_values_moves_each_variable_one_step_earlier():
    g = ub.compile_spec(verify.SWAP, horizon=6)
    v = np.random.default_rng(0).normal(size=int(g.offsets[-1]))
    for steps in (1, 2):
        out = ir.shift_values(g, v, steps)
        for vid in range(g.n_variables):  # the reference: a loop over the variables
            key = (g.robot[vid], g.kind[vid], g.step[vid] + steps)
            want = g.block(v, g.id(*key)) if g.has(*key) else g.block(g.init, vid)
            np.testing.assert_array_equal(g.block(out, vid), want)
