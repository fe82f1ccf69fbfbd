"""Every registered controller against one contract, and the registry's choice of implementation."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import (
    CONTROLLERS,
    EXACT,
    MODULAR,
    REGISTRY,
    LoopSettings,
    draw_noise,
    kalman_replay,
    make_controller,
    n_steps,
    noise_free,
    references,
    run_controller,
)
from unigbp_bench.control.gbp_distributed import DistributedRecedingGBP
from unigbp_bench.control.gbp_full import FullHorizonGBP
from unigbp_bench.control.gbp_receding import RecedingGBP
from unigbp_bench.settings import CommsSettings
from unigbp_bench.spec import load_spec

STD = 1e-6
RANGE = CommsSettings(radius=10.0)
#: (name, settings, the Run field that must be the Kalman filter's x_k|k, or None where no such claim holds:
#: the full-horizon window's belief of x_k holds the future control costs too)
CASES = [("gbp", LoopSettings(window=8), "x_filt"), ("gbp", LoopSettings(window=8, policy="full"), None),
         ("gbp", LoopSettings(window=8, iters=3, comms=RANGE), "x_filt"), ("lqr", LoopSettings(window=8), "x_est"),
         ("dlqr", LoopSettings(window=8), "x_est"), (MODULAR, LoopSettings(window=8), "x_est"),
         (EXACT, LoopSettings(window=8, comms=RANGE), "x_filt")]
IDS = ["gbp-receding", "gbp-full", "gbp-distributed", "lqr", "dlqr", "modular", "exact"]


def test_every_registered_controller_is_in_the_contract():
    assert set(REGISTRY) == {name for name, _, _ in CASES} == {*CONTROLLERS, MODULAR, EXACT}


@pytest.fixture(scope="module")
def spec():
    return noise_free(dataclasses.replace(load_spec("exp3"), duration=1.0), STD)


@pytest.mark.parametrize("name,settings,kalman", CASES, ids=IDS)
def test_contract(spec, name, settings, kalman):
    """Shapes, finite values, the plant's own equation and measurements on the seed's noise, the
    reference, the start of the plan, an estimate within the (near-perfect) sensing noise of the true
    state, and the Kalman filter where the controller estimates with one."""
    run = run_controller(spec, name, settings, seed=0)
    K, R = n_steps(spec), spec.n_robots
    assert run.controller == name
    assert run.x_true.shape == run.x_est.shape == run.plan.shape == run.ref.shape == (R, K + 1, 4)
    assert run.u.shape == (R, K, 2) and run.z.shape == (R, K + 1, spec.m_y)
    for a in (run.x_true, run.u, run.x_est, run.plan):
        assert np.all(np.isfinite(a))
    w, v = draw_noise(spec, K, seed=0)
    np.testing.assert_array_equal(run.x_true[:, 0], [r.start for r in spec.robots])
    np.testing.assert_allclose(run.x_true[:, 1:], run.x_true[:, :-1] @ spec.A_d.T + run.u @ spec.B_d.T + w,
                               rtol=0, atol=1e-12)
    np.testing.assert_allclose(run.z, run.x_true @ spec.sensor.T + v, rtol=0, atol=1e-12)
    np.testing.assert_array_equal(run.ref, references(spec, K))
    start = run.ref[:, 0] if name in ("lqr", "dlqr") else run.x_true[:, 0]  # the LQRs' plan is the reference
    np.testing.assert_array_equal(run.plan[:, 0], start)
    assert np.abs(run.x_est - run.x_true).max() < 10 * STD
    if kalman is not None:
        kf = kalman_replay(spec, run.u, run.z)
        np.testing.assert_allclose(getattr(run, kalman), kf, rtol=0, atol=1e-10)
    assert (run.gbp_iterations >= K) == (name in ("gbp", MODULAR, EXACT))  # GBP or Gauss-Newton iterations
    assert (run.comms is not None) == (name == "gbp" and settings.comms is not None)


def test_gbp_is_chosen_by_the_settings():
    assert type(make_controller("gbp", LoopSettings())) is RecedingGBP
    assert type(make_controller("gbp", LoopSettings(policy="full"))) is FullHorizonGBP
    assert type(make_controller("gbp", LoopSettings(comms=RANGE))) is DistributedRecedingGBP
    with pytest.raises(ValueError, match="receding"):
        make_controller("gbp", LoopSettings(policy="full", comms=RANGE))


def test_an_unknown_controller_is_refused():
    with pytest.raises(ValueError, match="unknown controller 'pid'"):
        make_controller("pid", LoopSettings())
