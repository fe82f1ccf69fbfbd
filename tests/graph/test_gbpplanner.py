"""gbpplanner's formulation (docs/model.md section 3): the spec keys, the IR compiler and the independent
GTSAM compiler against closed forms and each other."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench.graph import compile_spec
from unigbp_bench.solvers.gtsam_spec import solve_window
from unigbp_bench.spec import SpecError, parse_spec
from unigbp_bench.spec.library import growing_gaps
from unigbp_bench.spec.model import Planner


def doc(robots=3, horizon=12, **planner):
    d = {"mode": "planning", "time": {"dt": 0.25, "horizon": horizon}, "model": {"formulation": "gbpplanner"},
         "weights": {"Q": [1.0] * 4, "R": [1.0] * 2}, "robots": []}
    for i in range(robots):
        a = 2 * np.pi * i / robots + 0.1
        p = [4 * np.cos(a), 4 * np.sin(a)]
        d["robots"].append({"start": [*p, 0.0, 0.0], "goal": [-p[0], -p[1] + 0.3 * i]})
    if planner:
        d["planner"] = planner
    return d


def test_the_gaps_are_gbpplanners():
    # gbpplanner's variable steps for 40 steps of 0.25 s (its getVariableTimesteps with lookahead multiple 3)
    steps = [0, 1, 2, 3, 5, 7, 9, 12, 15, 18, 22, 26, 30, 35, 40]
    assert list(np.cumsum((0, *growing_gaps(40)))) == steps
    spec = parse_spec(doc(horizon=40))
    assert list(spec.planner.variable_steps(40)) == steps
    g = compile_spec(spec, collisions=False)
    assert list(g.get_layout().steps["x"]) == steps and "u" not in g.get_layout().steps


def test_the_constant_velocity_precision_inverts_the_white_noise_covariance():
    dt, sigma = np.array([0.25, 0.5, 1.25]), 0.1
    W = fac.cv_precision(dt, sigma)
    for f, h in enumerate(dt):
        cov = sigma ** 2 * np.kron([[h ** 3 / 3, h ** 2 / 2], [h ** 2 / 2, h]], np.eye(2))
        np.testing.assert_allclose(W[f] @ cov, np.eye(4), atol=1e-12)
    t = fac.ConstantVelocity()
    x0, x1 = np.array([[1.0, 2.0, 3.0, 4.0]]), np.array([[5.0, 6.0, 7.0, 8.0]])
    rho = t.residual([x0, x1], {"dt": np.array([0.5]), "b": np.zeros((1, 4))})
    np.testing.assert_allclose(rho[0], x1[0] - [1 + 0.5 * 3, 2 + 0.5 * 4, 3, 4])


def test_the_paper_formulation_is_the_default_and_hashes_as_before():
    d = doc()
    del d["model"]
    base = parse_spec(d)
    d["model"] = {"formulation": "paper"}
    assert parse_spec(d).fingerprint() == base.fingerprint()
    assert base.planner == Planner() and base.hinge_distance() == base.weights.safety_radius
    gb = parse_spec(doc())
    assert gb.fingerprint() != base.fingerprint()
    assert gb.hinge_distance() == pytest.approx(2.2 * gb.weights.robot_radius)


@pytest.mark.parametrize("change, key", [({"time": {"dt": 0.25, "horizon": 4, "gaps": [1, 3]}, "model": {}},
                                          "time.gaps"),
                                         ({"time": {"dt": 0.25, "horizon": 5, "gaps": [1, 3]}}, "time.gaps"),
                                         ({"mode": "tracking"}, "planner.horizon_prior")])
def test_bad_formulation_keys_name_the_key(change, key):
    d = doc()
    d.update(change)
    if d["mode"] == "tracking":
        for r in d["robots"]:
            r["reference"] = {"type": "state", "value": [0.0] * 4}
    with pytest.raises(SpecError) as err:
        parse_spec(d, "f.toml")
    assert err.value.key == key


def test_gbp_and_the_independent_gtsam_agree_on_the_linear_window():
    spec = parse_spec(doc(horizon=40))
    g = compile_spec(spec, collisions=False)
    ref = solve_window(g, spec=spec, covariances=False)
    sol = ub.solve(g, spec=spec)
    assert sol.converged and np.max(np.abs(sol.values - ref.values)) < 1e-8
    # the horizon state ends at the horizon prior: max_speed * T along the line to the goal
    x = sol.values.reshape(-1, 4)
    last = g.id(0, "x", 40)
    p0, goal = np.array(spec.robots[0].start[:2]), np.array(spec.robots[0].goal)
    e = (goal - p0) / np.linalg.norm(goal - p0)
    np.testing.assert_allclose(x[last, :2], p0 + min(np.linalg.norm(goal - p0), 2.0 * 10.0) * e, atol=1e-2)


def test_a_wrong_constant_velocity_precision_in_the_ir_is_caught(monkeypatch):
    spec = parse_spec(doc(horizon=20))
    ref = solve_window(compile_spec(spec, collisions=False), spec=spec, covariances=False)
    true = fac.cv_precision
    monkeypatch.setattr(fac, "cv_precision", lambda dt, s, q=2: true(dt, s, q) * np.array([1, 1, 1.5, 1.5]))
    bad = compile_spec(spec, collisions=False)
    assert np.max(np.abs(ub.solve(bad, spec=spec).values - ref.values)) > 1e-3


@pytest.mark.slow
def test_gbp_and_gtsam_reach_one_minimum_with_hinges():
    spec = parse_spec(doc(robots=2, horizon=20))
    g = compile_spec(spec)
    ref = solve_window(g, spec=spec, covariances=False)
    sol = ub.solve(g, spec=spec)
    assert ref.converged and sol.converged
    assert np.max(np.abs(sol.values - ref.values)) < 1e-4


def test_retarget_moves_a_gbpplanner_window_as_a_fresh_compile_does():
    from unigbp_bench.graph import retarget

    spec = parse_spec(doc(horizon=40))
    g = compile_spec(spec)
    starts = np.array([r.start for r in spec.robots]) + np.array([0.5, -0.2, 0.3, 0.1])
    retarget(g, spec, t0=0.25, starts=starts)
    fresh = compile_spec(spec, t0=0.25, starts=starts)
    np.testing.assert_array_equal(g.init, fresh.init)
    for a, b in zip(g.batches, fresh.batches, strict=True):
        assert a.name == b.name
        np.testing.assert_array_equal(a.W, b.W)
        for k in b.params:
            np.testing.assert_array_equal(a.params[k], b.params[k])


def test_collision_pairs_off_the_variable_steps_are_left_out_by_both_backends():
    spec = parse_spec(doc(robots=2, horizon=12))
    steps = spec.planner.variable_steps(12)  # 0, 1, 2, 3, 5, 7, 9, 12
    pairs = np.array([(0, 1, k) for k in range(1, 13)])
    g = compile_spec(spec, collision_pairs=pairs)
    col = next(b for b in g.batches if b.name == "collision")
    assert len(col) == len(steps) - 1
    ref = solve_window(g, spec=spec, covariances=False)  # the independent compiler: same factor count
    assert ref.values.shape == g.init.shape
