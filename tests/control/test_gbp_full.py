"""The full-horizon GBP controller: T2 in closed loop, and applied inputs clamped in its graph."""

import dataclasses

import numpy as np

from unigbp_bench.control import LoopSettings, noise_free, run_controller
from unigbp_bench.spec import load_spec


def test_converged_gbp_equals_finite_horizon_lqr_without_noise():
    """T2 in closed loop, the LQR's horizon to the run's end; the residual gap is T4's, of the order of
    the inverse measurement precision (a larger std than the receding test's: the 1e12-precision sensor
    nodes next to unit weights lose digits at 1e-6)."""
    std = 1e-5
    spec = noise_free(dataclasses.replace(load_spec("exp1"), duration=3.0), std)
    s = LoopSettings(policy="full", window=12, iters=None, schedule="sweep", tol=1e-11)
    gbp = run_controller(spec, "gbp", s, seed=0)
    lqr = run_controller(spec, "lqr", s, seed=0)
    assert np.abs(gbp.u - lqr.u).max() < 1e-7
    assert np.abs(gbp.x_est - gbp.x_true).max() < 10 * std
    assert gbp.x_filt is None  # one graph over the run: nothing is carried
