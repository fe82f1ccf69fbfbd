"""The classical stacks: the Kalman filter's estimate, the tracking LQR's gains per horizon, dlqr."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.baselines.lqr import dlqr_gain, dlqr_tracking_input, finite_horizon_lqr, reference_feedforward
from unigbp_bench.control import LoopSettings, kalman_replay, n_steps, noise_free, references, run_controller
from unigbp_bench.control.kf_lqr import TrackingGains
from unigbp_bench.spec import load_spec


def short(seconds=2.0):
    return dataclasses.replace(load_spec("exp1"), duration=seconds)


def test_tracking_gains_are_computed_once_per_horizon():
    gains = TrackingGains(short())
    assert gains(7) is gains(7) and gains(7).K.shape == (7, 6, 4)  # the input augmented with the residual


@pytest.mark.parametrize("policy", ["receding", "full"])
def test_lqr_input_is_the_tracking_lqr_over_the_window(policy):
    """u_k is the first input of the soft-dynamics tracking LQR (its own Riccati recursion per step) from
    the estimate, over the window (receding) or to the run's end (full)."""
    spec = short()
    s = LoopSettings(policy=policy, window=10)
    run = run_controller(spec, "lqr", s, seed=0)
    K, w = n_steps(spec), spec.weights
    refs = references(spec, K + (s.window if policy == "receding" else K) + 1)
    for k in (0, 5, K - 1):
        N = s.window if policy == "receding" else K - k
        for i in range(2):
            lqr = finite_horizon_lqr(spec.A_d, spec.B_d, w.Q, w.R, w.S, refs[i, k:k + N + 1],
                                     W_dyn=w.sigma_dynamics ** -2 * np.eye(4))
            np.testing.assert_allclose(run.u[i, k], lqr.policy(0, run.x_est[i, k])[:2], rtol=0, atol=1e-9)


@pytest.mark.parametrize("law", ["lqr", "dlqr"])
def test_the_stack_acts_on_the_kalman_filters_estimate(law):
    spec = short()
    run = run_controller(spec, law, LoopSettings(window=10), seed=1)
    np.testing.assert_allclose(run.x_est, kalman_replay(spec, run.u, run.z), rtol=0, atol=1e-12)
    np.testing.assert_array_equal(run.plan, run.ref)  # it plans nothing: its plan is the reference


def test_dlqr_input_is_the_stationary_gain_with_feed_forward():
    spec = noise_free(short())
    s = LoopSettings(window=10)
    run = run_controller(spec, "dlqr", s, seed=0)
    K = n_steps(spec)
    refs = references(spec, K + s.window + 1)
    gain = dlqr_gain(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R)
    for i in range(2):
        u_ff = reference_feedforward(spec.A_d, spec.B_d, refs[i])
        expect = [dlqr_tracking_input(gain, run.x_est[i, k], refs[i, k], u_ff[k]) for k in range(K)]
        np.testing.assert_allclose(run.u[i], expect, rtol=0, atol=1e-12)
