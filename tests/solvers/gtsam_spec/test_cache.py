"""Repeated windows (:mod:`unigbp_bench.solvers.gtsam_spec.cache`): the kept WindowCache and the warm
start, against a fresh compile."""

import dataclasses

import gtsam
import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import graph as ir
from unigbp_bench.randspec import random_spec
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers import gtsam_spec
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec.native import add_window_factors
from unigbp_bench.studies import verify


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
    idx = sg.ir_index(sg.ir_positions(g))
    return res.flat[idx], res.iterations, sg


@pytest.mark.parametrize("case", ["exp2", "exp3", "random"])
def test_kept_cache_equals_a_fresh_compile_on_retargeted_windows(case):
    if case == "random":
        spec = random_spec(np.random.default_rng(7), robots=3, mode="planning", horizon=15, collisions=True)
        windows, horizon = 4, 15
    else:
        from unigbp_bench.control import run_references

        spec, windows, horizon = run_references(ub.load_spec(case)), 3, 50
        gtsam_spec.clear_window_caches()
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
        f = wc.layout.frame
        hard = []
        add_window_factors(f, fg, hard, start_cov=None, measurements=None, known_inputs=None,
                           **{k: window[k] for k in ("t0", "starts")})
        ours = gtsam.GaussianFactorGraph()
        ours.push_back(wc.fixed)
        ours.push_back(fg.linearize(f.zero))
        fresh = sg.graph.linearize(sg.zero())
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
    Gauss-Newton iterations in all than from the seed, at the same minima. The parting is included: over
    the approach alone the warm start can cost more (the start changes the count by a few either way at
    active hinges: see the test above)."""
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

def test_shift_values_moves_each_variable_one_step_earlier():
    g = ub.compile_spec(verify.SWAP, horizon=6)
    v = np.random.default_rng(0).normal(size=int(g.offsets[-1]))
    for steps in (1, 2):
        out = ir.shift_values(g, v, steps)
        for vid in range(g.n_variables):  # the reference: a loop over the variables
            key = (g.robot[vid], g.kind[vid], g.step[vid] + steps)
            want = g.block(v, g.id(*key)) if g.has(*key) else g.block(g.init, vid)
            np.testing.assert_array_equal(g.block(out, vid), want)
