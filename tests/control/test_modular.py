"""The modular stack: planning specs only; the tracking LQR follows the planner's states."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import LoopSettings, kalman_replay, run_controller
from unigbp_bench.spec import load_spec


def test_modular_needs_a_planning_spec():
    with pytest.raises(ValueError, match="planning-mode spec"):
        run_controller(dataclasses.replace(load_spec("exp1"), duration=1.0), "modular", LoopSettings(), seed=0)


def test_modular_acts_on_the_kalman_filters_estimate_and_keeps_the_robots_apart():
    spec = dataclasses.replace(load_spec("exp3"), duration=2.0)
    run = run_controller(spec, "modular", LoopSettings(window=15), seed=0)
    np.testing.assert_allclose(run.x_est, kalman_replay(spec, run.u, run.z), rtol=0, atol=1e-12)
    assert run.gbp_iterations >= run.u.shape[1]  # the planner's Gauss-Newton iterations: at least one a step
    gap = np.linalg.norm(run.plan[0, 1:, :2] - run.plan[1, 1:, :2], axis=1)
    assert gap.min() > 2 * spec.weights.robot_radius  # the planned states keep the robots apart
