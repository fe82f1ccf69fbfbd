"""The reference of a closed-loop run: a spec's own references, or the run-long line to a goal."""

import dataclasses

import numpy as np

from unigbp_bench.control import n_steps, references, run_references
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.comms import circle_swap_spec


def test_a_spec_with_references_is_followed_as_it_is():
    spec = load_spec("exp3")
    assert run_references(spec) is spec
    K = n_steps(spec)
    t = spec.dt * np.arange(K + 1)
    np.testing.assert_array_equal(references(spec, K), [r.reference(t) for r in spec.robots])


def test_a_goal_only_robot_follows_the_line_from_its_start_over_the_run():
    swap = circle_swap_spec(2)
    robots = tuple(dataclasses.replace(r, reference=None, goal=-r.start[:2]) for r in swap.robots)
    spec = dataclasses.replace(swap, robots=robots, duration=2.0)
    K = n_steps(spec)
    ref = references(spec, K + 5)
    starts = np.array([r.start[:2] for r in spec.robots])
    goals = np.array([r.goal for r in spec.robots])
    for k in (0, 7, K):  # linear in time from the start at k = 0 to the goal at k = K
        np.testing.assert_allclose(ref[:, k, :2], starts + (goals - starts) * k / K, atol=1e-12)
    np.testing.assert_allclose(ref[:, K:, :2], np.repeat(goals[:, None], 6, axis=1), atol=1e-12)  # held after
