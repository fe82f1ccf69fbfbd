"""The receding-window GBP controller: T2 in closed loop, and the Kalman filter it carries (T1)."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import CARRIES, LoopSettings, kalman_replay, noise_free, run_controller
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.verify import position_sensor


def short(name="exp1", seconds=3.0):
    spec = load_spec(name)
    return dataclasses.replace(spec, duration=seconds)


def test_converged_gbp_equals_finite_horizon_lqr_without_noise():
    """T2 in closed loop; the residual gap is T4's (the tracking costs pull the estimate), of the order
    of the inverse measurement precision."""
    std = 1e-6
    spec = noise_free(short(), std)
    s = LoopSettings(policy="receding", window=12, iters=None, schedule="sweep", tol=1e-11)
    gbp = run_controller(spec, "gbp", s, seed=0)
    lqr = run_controller(spec, "lqr", s, seed=0)
    assert np.abs(gbp.u - lqr.u).max() < 1e-8
    assert np.abs(gbp.x_est - gbp.x_true).max() < 10 * std


def test_few_flood_iterations_do_not_reach_the_lqr():
    spec = noise_free(short())
    lqr = run_controller(spec, "lqr", LoopSettings(window=12), seed=0)
    gbp = run_controller(spec, "gbp", LoopSettings(window=12, iters=1, schedule="flood"), seed=0)
    assert np.abs(gbp.u - lqr.u).max() > 1e-2


@pytest.mark.parametrize("sensor,period", [("full", 1), ("position", 1), ("position", 3)])
def test_receding_gbp_carries_the_kalman_filter(sensor, period):
    """The carried start prior is the message from the past: x_k's belief from it and z_k is the
    filterpy Kalman filter's x_k|k, fed the run's own inputs and measurements; the ablation that
    carries the window belief (control costs included) is not."""
    spec = short("exp1", 4.0)
    spec = position_sensor(spec) if sensor == "position" else spec
    spec = dataclasses.replace(spec, measurement_period=period)
    runs = {carry: run_controller(spec, "gbp", LoopSettings(window=15, schedule="sweep", carry=carry), seed=1)
            for carry in CARRIES}
    kf = kalman_replay(spec, runs["past"].u, runs["past"].z)
    assert np.abs(runs["past"].x_filt - kf).max() < 1e-10
    kf_belief = kalman_replay(spec, runs["belief"].u, runs["belief"].z)
    assert np.abs(runs["belief"].x_filt - kf_belief).max() > 1e-3


def test_position_only_sensing_estimates_velocity_like_the_kalman_filter():
    """Position-only sensor, noisy: GBP acts on a velocity estimate as good as the KF's (KF + LQR run on
    the same noise), where carrying the window belief is many times worse."""
    spec = position_sensor(short("exp1", 6.0))
    vel = slice(2, 4)

    def velocity_rmse(run):
        return np.sqrt(np.mean(np.sum((run.x_est[..., vel] - run.x_true[..., vel]) ** 2, axis=-1)))
    kf = velocity_rmse(run_controller(spec, "lqr", LoopSettings(window=30), seed=0))
    gbp = velocity_rmse(run_controller(spec, "gbp", LoopSettings(window=30, schedule="sweep"), seed=0))
    old = velocity_rmse(run_controller(spec, "gbp", LoopSettings(window=30, schedule="sweep", carry="belief"), seed=0))
    assert gbp < 1.2 * kf
    assert old > 5 * kf


def gapped_swap(seconds=2.0):
    """Two robots head-on in gbpplanner's formulation: 15 state variables over 40 steps (gaps 1..5)."""
    from unigbp_bench.studies.verify.claims import GBP_SWAP

    return dataclasses.replace(GBP_SWAP, duration=seconds)


def test_a_gapped_window_moves_by_gbpplanners_rule():
    """With gaps nothing shifts: after a control step the window's numbers are those of a window
    compiled afresh at the new start (the start prior, the horizon prior's target), and the engine
    keeps every message and mean it had; iterated, it solves that window as GTSAM does."""
    from unigbp_bench.control.gbp_receding import RecedingGBP
    from unigbp_bench.control.gbp_steps import receding_shift
    from unigbp_bench.graph import compile_spec
    from unigbp_bench.solvers.gtsam_spec import solve_window

    spec = gapped_swap()
    assert receding_shift(spec, 40) == 0 and receding_shift(load_spec("exp3"), 12) == 1
    ctl = RecedingGBP()
    s = LoopSettings(window=40, tol=1e-10, max_iters=3000)
    ctl.reset(spec, s)
    from unigbp_bench.control.loop import Observation

    x0 = np.array([r.start for r in spec.robots])
    obs = Observation(k=0, z=x0, has_z=True, positions=x0[:, :2])
    ctl.act(obs)
    msgs, means = ctl.engine.state.msg_eta.copy(), ctl.engine.state.means.copy()
    x1 = x0 + np.array([[0.1, 0.0, 0.4, 0.0], [-0.1, 0.0, -0.4, 0.0]])
    obs = Observation(k=1, z=x1, has_z=True, positions=x1[:, :2])
    window = ctl.window(obs)
    g, engine = ctl.next_window(obs, window)
    assert np.array_equal(engine.state.msg_eta, msgs) and np.array_equal(engine.state.means, means)
    fresh = compile_spec(spec, horizon=40, **window)
    assert [b.name for b in g.batches] == [b.name for b in fresh.batches]
    for a, b in zip(g.batches, fresh.batches, strict=True):
        assert np.array_equal(a.var_ids, b.var_ids) and np.allclose(a.W, b.W, rtol=1e-15, atol=0)
        for key in b.params:
            assert np.allclose(a.params[key], b.params[key], rtol=1e-15, atol=0), (b.name, key)
    assert np.allclose(g.init, fresh.init, rtol=1e-15, atol=0)
    ctl.graph, ctl.engine = g, engine
    ctl.run_window()
    ref = solve_window(g, spec=spec, covariances=False)
    X = g.ids("x").ravel()
    assert np.abs(ctl.means(X) - g.gather(ref.values, X)).max() < 1e-6


@pytest.mark.slow
def test_gapped_closed_loop_swaps_without_collision():
    """gbpplanner's formulation in closed loop, centralised and distributed GBP and the exact MAP: the
    robots pass each other, never closer than 2 x robot radius, and reach their goals; converged GBP
    applies the exact MAP's inputs."""
    from unigbp_bench.settings import CommsSettings
    from unigbp_bench.studies.comms import GOAL_TOL, goals, run_metrics

    spec = gapped_swap(14.0)
    s = LoopSettings(window=40, tol=1e-10, max_iters=3000)
    runs = {"exact": run_controller(spec, "exact", s, seed=0),
            "gbp": run_controller(spec, "gbp", s, seed=0),
            "distributed": run_controller(spec, "gbp", dataclasses.replace(s, comms=CommsSettings(radius=10.0)),
                                          seed=0)}
    for run in runs.values():
        m = run_metrics(run.x_true, spec)
        assert m["collisions"] == 0 and m["min_distance"] > 2 * spec.weights.robot_radius
        assert np.isfinite(m["makespan"])  # every robot within GOAL_TOL of its goal
        assert np.all(np.linalg.norm(run.x_true[:, -1, :2] - goals(spec), axis=1) < GOAL_TOL)
    assert np.abs(runs["gbp"].u - runs["exact"].u).max() < 1e-4
    assert np.abs(runs["distributed"].u - runs["exact"].u).max() < 1e-4


def test_a_shifted_window_seeds_its_new_last_step_from_the_plan():
    """The step a shifted window appends starts at the previous plan carried on by the dynamics,
    x_N = A_d x_N + B_d u_{N-1} with u_{N-1} held, not at the reference; the rest is the shifted plan."""
    from unigbp_bench.control.gbp_receding import RecedingGBP
    from unigbp_bench.control.loop import Observation

    spec = short("exp3", 1.0)
    s = LoopSettings(policy="receding", window=10, schedule="cluster")
    ctrl = RecedingGBP()
    ctrl.reset(spec, s)
    N = s.window
    starts = np.array([r.start for r in spec.robots])
    obs = Observation(k=0, z=starts, has_z=True, positions=starts[:, :2])
    ctrl.act(obs)
    g = ctrl.graph
    x_N = ctrl.means(g.ids("x", [N])[:, 0])
    u_last = ctrl.means(g.ids("u", [N - 1])[:, 0])
    plan = ctrl.means(g.ids("x", [2])[:, 0])
    g, eng = ctrl.next_window(obs, ctrl.window(dataclasses.replace(obs, k=1)))
    seeded = eng.means[g.ids("x", [N])[:, 0], :spec.n]
    np.testing.assert_allclose(seeded, x_N @ spec.A_d.T + u_last @ spec.B_d.T, rtol=0, atol=1e-14)
    np.testing.assert_allclose(eng.means[g.ids("u", [N - 1])[:, 0], :spec.m], u_last, rtol=0, atol=1e-14)
    np.testing.assert_allclose(eng.means[g.ids("x", [1])[:, 0], :spec.n], plan, rtol=0, atol=1e-14)
