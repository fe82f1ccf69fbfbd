"""The spec compiler (unigbp_bench.graph.compiler) against hand counts, and retarget against compiling again."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.randspec import random_spec


def _counts(g):
    out = {}
    for b in g.batches:
        out[b.name] = out.get(b.name, 0) + len(b)
    return out


def test_compile_spec_tracking_counts_by_hand():
    spec = random_spec(np.random.default_rng(1), robots=2, mode="tracking", horizon=6)
    R, N = 2, 6
    g = ub.compile_spec(spec)
    assert g.n_variables == R * (N + 1) + R * N
    assert _counts(g) == {"start": R, "dynamics": R * N, "effort": R * N, "tracking": R * (N + 1)}
    known = ub.compile_spec(spec, known_inputs=np.zeros((R, N, spec.m)))
    assert known.n_variables == R * (N + 1) and not known.has(0, "u", 0)
    assert _counts(known) == {"start": R, "dynamics_known_input": R * N, "tracking": R * (N + 1)}
    mask = np.zeros((R, N + 1), bool)
    mask[0, [0, 3]] = mask[1, 2] = True
    meas = ub.compile_spec(spec, measurements={"z": np.zeros((R, N + 1, spec.n)), "mask": mask}, objective=False)
    assert _counts(meas) == {"start": R, "dynamics": R * N, "sensor_prior": 3, "measurement": 3}
    assert meas.has(0, "y", 3) and meas.has(1, "y", 2) and not meas.has(1, "y", 3)


def test_compile_spec_planning_counts_and_collision_pairs():
    spec = random_spec(np.random.default_rng(2), robots=3, mode="planning", horizon=5)
    R, N = 3, 5
    g = ub.compile_spec(spec, collisions=True)
    assert g.n_variables == 2 * R * (N + 1) + R * N
    assert _counts(g) == {"start": R, "dynamics": R * N, "effort": R * N, "reference_prior": R * (N + 1),
                          "plan_tracking": R * (N + 1), "collision": 3 * N}
    col = next(b for b in g.batches if b.name == "collision")
    pairs = {(g.robot[a], g.robot[b], g.step[a]) for a, b in col.var_ids}
    assert pairs == {(i, j, k) for i, j in [(0, 1), (0, 2), (1, 2)] for k in range(1, N + 1)}
    some = ub.compile_spec(spec, collisions=True, collision_pairs=[[0, 2, 4], [1, 2, 1]])
    col = next(b for b in some.batches if b.name == "collision")
    assert {(some.robot[a], some.robot[b], some.step[a]) for a, b in col.var_ids} == {(0, 2, 4), (1, 2, 1)}
    assert "collision" not in _counts(ub.compile_spec(spec, collisions=False))
    # the variables another window's pairs would give this one, and its window naming them
    ids = ub.graph.collision_rewired(g, [[0, 2, 4], [1, 2, 1]])
    np.testing.assert_array_equal(ids, col.var_ids)
    np.testing.assert_array_equal(g.layout.window.collision_pairs, [[0, 2, 4], [1, 2, 1]])
    np.testing.assert_array_equal(ub.graph.collision_rewired(some, None), g.batches[-1].var_ids)  # None: every pair
    assert some.layout.window.collision_pairs is None
    with pytest.raises(ValueError, match="collision factors"):
        ub.graph.collision_rewired(ub.compile_spec(spec, collisions=False), [[0, 1, 1]])


@pytest.mark.parametrize("name", ["exp1", "exp3"])
def test_retarget_rewrites_the_window_compile_spec_builds(name):
    """A window retargeted in place has every number of the window compiled afresh: precisions, targets,
    sensor priors and initial values."""
    spec = ub.load_spec(name)
    R, n, m_y = spec.n_robots, spec.n, spec.m_y
    rng = np.random.default_rng(4)
    N = 9

    def args(t0):
        z = np.zeros((R, N + 1, m_y))
        z[:, 0] = rng.normal(size=(R, m_y))
        mask = np.zeros((R, N + 1), bool)
        mask[:, 0] = True
        starts = np.array([r.start for r in spec.robots]) + rng.normal(scale=0.1, size=(R, n))
        G = rng.normal(size=(R, n, n))
        return dict(t0=t0, starts=starts, start_cov=1e-3 * (G @ np.swapaxes(G, 1, 2) + np.eye(n)),
                    measurements={"z": z, "mask": mask})
    g = ub.compile_spec(spec, horizon=N, **args(0.0))
    new = args(0.7)
    ub.graph.retarget(g, spec, **new)
    ref = ub.compile_spec(spec, horizon=N, **new)
    np.testing.assert_array_equal(g.init, ref.init)
    for a, b in zip(g.batches, ref.batches, strict=True):
        np.testing.assert_allclose(a.W, b.W, rtol=1e-15)
        for key in b.params:
            np.testing.assert_array_equal(a.params[key], b.params[key])
    assert g.layout.t0 == 0.7 and g.layout.window.kwargs()["t0"] == 0.7
    np.testing.assert_array_equal(g.layout.window.starts, new["starts"])
    # a step without its measurement: the sensor node stays, saying nothing, and the window is no
    # longer one compile_spec builds
    quiet = dict(new, measurements={"z": new["measurements"]["z"], "mask": np.zeros((R, N + 1), bool)})
    ub.graph.retarget(g, spec, **quiet)
    sens = next(b for b in g.batches if b.name == "sensor_prior")
    assert np.all(sens.W == 0) and g.layout.window is None
    ub.graph.retarget(g, spec, **new)  # measured again: the numbers of the compiled window once more
    np.testing.assert_array_equal(sens.W, ref.batches[[b.name for b in ref.batches].index("sensor_prior")].W)
    np.testing.assert_array_equal(g.init, ref.init)
