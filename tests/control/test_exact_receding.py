"""The exact-MAP receding controller: GTSAM on the GBP controller's own windows."""

import dataclasses

import numpy as np

from unigbp_bench.control import LoopSettings, kalman_replay, run_controller
from unigbp_bench.settings import CommsSettings
from unigbp_bench.spec import load_spec


def test_exact_map_is_converged_gbp_on_the_same_windows():
    """Centralised GBP iterated to convergence solves the same windows: the same inputs (to its
    tolerance); and the state estimate is the Kalman filter's (the message from the past)."""
    spec = dataclasses.replace(load_spec("exp3"), duration=1.0)
    s = LoopSettings(window=8, tol=1e-10, max_iters=5000)
    exact = run_controller(spec, "exact", s, seed=0)
    gbp = run_controller(spec, "gbp", s, seed=0)
    assert np.abs(exact.u - gbp.u).max() < 1e-5
    assert np.abs(exact.x_filt - kalman_replay(spec, exact.u, exact.z)).max() < 1e-10


def test_with_comms_out_of_range_robots_plan_alone():
    """Radius 0: no collision factors, so each robot's window is its own; the same inputs as the
    exact MAP of the collision-free spec."""
    spec = dataclasses.replace(load_spec("exp3"), duration=1.0)
    alone = run_controller(spec, "exact", LoopSettings(window=8, comms=CommsSettings(radius=0.0)), seed=0)
    free = run_controller(dataclasses.replace(spec, collisions=False), "exact", LoopSettings(window=8), seed=0)
    assert np.abs(alone.u - free.u).max() < 1e-9
