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
