"""The plant, its noise draws and its measurement schedule, against the equations written out."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import LoopSettings, Plant, draw_noise, measured, n_steps, noise_free, run_controller
from unigbp_bench.spec import load_spec


def short(name="exp1", seconds=3.0):
    return dataclasses.replace(load_spec(name), duration=seconds)


def test_plant_follows_its_equation_with_the_drawn_noise():
    spec = short()
    spec = dataclasses.replace(spec, noise=dataclasses.replace(spec.noise, process_std=np.full(4, 1e-3)))
    K = n_steps(spec)
    w, v = draw_noise(spec, K, seed=5)
    assert w.shape == (2, K, 4) and v.shape == (2, K + 1, spec.m_y)
    # the draw order: one generator seeded (noise.seed, seed), process noise first, then measurement noise
    rng = np.random.default_rng([spec.noise.seed, 5])
    np.testing.assert_array_equal(w, rng.normal(size=w.shape) * 1e-3)
    np.testing.assert_array_equal(v, rng.normal(size=v.shape) * spec.noise.measurement_std)
    plant = Plant(spec, w, v)
    x = np.array([r.start for r in spec.robots])
    u = np.random.default_rng(0).normal(size=(K, 2, 2))
    for k in range(K):
        for i in range(2):
            np.testing.assert_allclose(plant.measure()[i], spec.sensor @ x[i] + v[i, k], rtol=0, atol=1e-14)
        plant.step(u[k])
        x = np.array([spec.A_d @ x[i] + spec.B_d @ u[k, i] + w[i, k] for i in range(2)])
        np.testing.assert_allclose(plant.x, x, rtol=0, atol=1e-12)
    assert plant.k == K


def test_a_full_covariance_is_the_noise_covariance():
    cov = np.array([[4e-4, 1e-4, 0, 0], [1e-4, 2e-4, 0, 0], [0, 0, 1e-6, 0], [0, 0, 0, 0]])
    spec = dataclasses.replace(short(seconds=20.0), noise=dataclasses.replace(load_spec("exp1").noise, process_cov=cov))
    w, _ = draw_noise(spec, 20000, seed=0)
    sample = np.cov(w.reshape(-1, 4).T)
    np.testing.assert_allclose(sample, cov, atol=4e-6)
    assert np.all(w[..., 3] == 0.0)  # a zero eigenvalue: no noise on that axis


def test_same_seed_same_noise_for_every_controller():
    spec = dataclasses.replace(short(), noise=dataclasses.replace(load_spec("exp1").noise,
                                                                  process_std=np.full(4, 1e-3)))
    a = run_controller(spec, "dlqr", LoopSettings(window=10), seed=3)
    b = run_controller(spec, "dlqr", LoopSettings(window=10), seed=3)
    c = run_controller(spec, "dlqr", LoopSettings(window=10), seed=4)
    np.testing.assert_array_equal(a.x_true, b.x_true)
    assert np.abs(a.x_true - c.x_true).max() > 1e-6


@pytest.mark.parametrize("period", [1, 3])
def test_measured_every_period_from_step_zero(period):
    spec = dataclasses.replace(short(), measurement_period=period)
    assert [k for k in range(10) if measured(spec, k)] == list(range(0, 10, period))


def test_noise_free_keeps_only_a_tiny_measurement_noise():
    spec = noise_free(short(), 1e-7)
    np.testing.assert_array_equal(spec.noise.measurement_std, np.full(spec.m_y, 1e-7))
    np.testing.assert_array_equal(spec.noise.process_std, np.zeros(4))
    assert spec.weights.sigma_measurement == 1e-7 and spec.noise.process_cov is None
    w, v = draw_noise(spec, 10, seed=0)
    assert np.all(w == 0.0) and 0 < np.abs(v).max() < 1e-5
