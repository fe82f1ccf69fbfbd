"""The estimators: the message from the past against one Kalman step written out by hand, and the
filter bank of the classical stacks against the batch filter."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.baselines.kalman import spec_noise
from unigbp_bench.control import KalmanBank, LoopSettings, PastMessage, kalman_replay, run_controller
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.verify import position_sensor


@pytest.mark.parametrize("has_z", [True, False])
def test_the_message_from_the_past_is_one_kalman_step_in_closed_form(has_z):
    """x_k|k and x_k+1|k (and covariances) written out by hand: the update with z_k (or none), then the
    prediction with the applied input and sigma_dynamics^2 I; twice, so the retargeted graph is checked."""
    spec = position_sensor(load_spec("exp3"))
    Q_proc, R_meas, _ = spec_noise(spec)
    A, B, C = spec.A_d, spec.B_d, spec.sensor
    rng = np.random.default_rng(11)
    past = PastMessage(spec)
    for _ in range(2):
        m0 = rng.normal(size=(2, 4))
        G = rng.normal(size=(2, 4, 4))
        P0 = 0.01 * (G @ np.swapaxes(G, 1, 2) + np.eye(4))
        z, u = rng.normal(size=(2, 2)), rng.normal(size=(2, 2))
        xf, Pf, xp, Pp = past(m0, P0, z, has_z, u)
        for i in range(2):
            m, P = m0[i], P0[i]
            if has_z:
                S = C @ P @ C.T + R_meas
                Kg = np.linalg.solve(S, C @ P).T
                m, P = m + Kg @ (z[i] - C @ m), P - Kg @ S @ Kg.T
            np.testing.assert_allclose(xf[i], m, atol=1e-12)
            np.testing.assert_allclose(Pf[i], P, atol=1e-12)
            np.testing.assert_allclose(xp[i], A @ m + B @ u[i], atol=1e-12)
            np.testing.assert_allclose(Pp[i], A @ P @ A.T + Q_proc, atol=1e-12)


@pytest.mark.parametrize("period", [1, 3])
def test_the_filter_bank_step_by_step_is_the_batch_filter(period):
    """KalmanBank fed a run's inputs and measurements one step at a time gives kalman_replay's x_k|k
    (filterpy's batch filter), skipping the updates between measurements."""
    spec = dataclasses.replace(position_sensor(load_spec("exp1")), duration=2.0, measurement_period=period)
    run = run_controller(spec, "dlqr", LoopSettings(window=10), seed=2)
    bank = KalmanBank(spec)
    K = run.u.shape[1]
    est = []
    for k in range(K + 1):
        est.append(bank.update(run.z[:, k], k % period == 0))
        if k < K:
            bank.predict(run.u[:, k])
    np.testing.assert_allclose(np.swapaxes(est, 0, 1), kalman_replay(spec, run.u, run.z), rtol=0, atol=1e-12)
