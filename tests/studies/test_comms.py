"""The comms study, the distributed closed loop and `solve --distributed`, against independent references."""

import csv
import dataclasses
import math

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import cli
from unigbp_bench.control import LoopSettings, run_controller
from unigbp_bench.settings import CommsSettings
from unigbp_bench.solvers import solve_gtsam
from unigbp_bench.studies import comms as study


def test_circle_swap_geometry():
    spec = study.circle_swap_spec(16)
    p = np.array([r.start[:2] for r in spec.robots])
    rho = 16 * study.SPACING / (2 * np.pi)
    np.testing.assert_allclose(np.linalg.norm(p, axis=1), rho, rtol=1e-12)
    gaps = np.linalg.norm(p - np.roll(p, 1, axis=0), axis=1)  # chords between neighbours
    np.testing.assert_allclose(gaps, 2 * rho * np.sin(np.pi / 16), rtol=1e-12)
    np.testing.assert_allclose(study.goals(spec), -p, atol=1e-12)  # antipodal
    assert spec.collisions and spec.mode == "planning"
    small = study.circle_swap_spec(2)
    np.testing.assert_allclose(np.linalg.norm(small.robots[0].start[:2]), study.MIN_CIRCLE)


def test_run_metrics_on_a_hand_made_trajectory():
    """Two robots on parallel lines 1 m apart, robot 0 at 4 s^3 and robot 1 at 4 s (s = t / T) along them:
    1 m apart at both ends (a collision pair: 1 < 2 x 0.6 m). Robot 0's velocity is v_x(t) = t^2: its
    dimensionless jerk is T^3 / v_peak^2 * sum |d^2 v / dt^2|^2 dt with
    d^2 v / dt^2 = 2 exactly (second differences of a quadratic): 4 (K - 1) / K."""
    spec = study.circle_swap_spec(2)
    spec = dataclasses.replace(spec, robots=tuple(dataclasses.replace(r, reference=None, goal=g) for r, g in
                                                 zip(spec.robots, [np.array([4.0, 0.0]), np.array([4.0, 1.0])],
                                                     strict=True)))
    K, dt = 50, spec.dt
    t = dt * np.arange(K + 1)
    x = np.zeros((2, K + 1, 4))
    x[0, :, 0] = t ** 3 / 3 * 4.0 / (t[-1] ** 3 / 3)  # ends at 4 m
    x[0, :, 2] = t ** 2
    x[1, :, 0] = 4.0 * t / t[-1]
    x[1, :, 1] = 1.0
    x[1, :, 2] = 1.0
    m = study.run_metrics(x, spec)
    assert m["collisions"] == 1  # distance 1 < 1.2 at t = 0
    assert m["min_distance"] == pytest.approx(1.0)
    inside = 0
    for k in range(K + 1):  # time steps with the pair closer than r*, one by one
        gap = math.hypot(x[0, k, 0] - x[1, k, 0], x[0, k, 1] - x[1, k, 1])
        inside += gap < spec.weights.safety_radius
    assert 0 < inside < K + 1
    assert m["time_inside_r_star"] == pytest.approx(inside * dt)
    goal = [(4.0, 0.0), (4.0, 1.0)]
    first = next(k for k in range(K + 1) if all(math.dist(x[i, k, :2], goal[i]) < study.GOAL_TOL for i in range(2)))
    assert 0 < first < K
    assert m["makespan"] == pytest.approx(first * dt)
    assert m["path_length"] == pytest.approx(4.0)
    ldj0 = -math.log(4 * (K - 1) / K)
    # robot 1 has constant velocity: no jerk at all, -ln of the floor; the mean of the two
    assert m["log_dimensionless_jerk"] == pytest.approx(0.5 * (ldj0 - math.log(1e-300)), rel=1e-12)


def test_distributed_closed_loop_on_an_ideal_network_is_the_central_one():
    spec = dataclasses.replace(study.circle_swap_spec(4), duration=1.0)
    central = run_controller(spec, "gbp", LoopSettings(window=8, iters=3, schedule="robots"), seed=0)
    dist = run_controller(spec, "gbp", LoopSettings(window=8, iters=3, comms=CommsSettings()), seed=0)
    np.testing.assert_allclose(dist.x_true, central.x_true, rtol=0, atol=1e-12)
    assert np.all(dist.comms["neighbours"] == 3) and np.all(dist.comms["bytes_external"] > 0)


def test_distributed_closed_loop_without_range_has_no_collision_factors():
    spec = dataclasses.replace(study.circle_swap_spec(4), duration=1.0)
    alone = run_controller(dataclasses.replace(spec, collisions=False), "gbp",
                           LoopSettings(window=8, iters=3, schedule="robots"), seed=0)
    dist = run_controller(spec, "gbp", LoopSettings(window=8, iters=3, comms=CommsSettings(radius=0.0)), seed=0)
    np.testing.assert_allclose(dist.x_true, alone.x_true, rtol=0, atol=1e-12)
    assert not dist.comms["messages_external"].any() and not dist.comms["neighbours"].any()


@pytest.mark.slow
def test_the_study_writes_its_table_and_figures(tmp_path):
    assert study.run_comms(tmp_path, seeds=1, sizes=[4], gammas=(0.0, 0.5), radii=(math.inf,), base_robots=4,
                           progress=False) == 0
    folder = tmp_path / "comms"
    for name in ("comms.csv", "comms.md", "comms_vs_gamma.png", "comms_vs_radius.png", "comms_vs_team.png",
                 "comms_error.png"):
        assert (folder / name).stat().st_size > 0
    rows = list(csv.DictReader((folder / "comms.csv").open()))
    assert [r["sweep"] for r in rows] == ["gamma", "gamma", "radius", "team"]
    by_gamma = {float(r["gamma"]): r for r in rows if r["sweep"] == "gamma"}
    # two of four robots blacked out each step: their links carry nothing
    assert float(by_gamma[0.5]["bytes_external_per_robot_step"]) < float(by_gamma[0.0]["bytes_external_per_robot_step"])
    md = (folder / "comms.md").read_text()
    assert "| sweep | Robots | gamma |" in md and "The nonlinear first window" in md


def test_window_error_reaches_gtsam_on_an_ideal_network():
    curve = study.window_error(study.circle_swap_spec(4), CommsSettings(), iters=150)
    assert curve["error"][0] > 1e-2 and curve["error"][-1] < 1e-8
    assert np.all(np.diff(curve["messages"]) > 0)


def test_solve_distributed_cli(tmp_path, capsys, swap_spec):
    spec = swap_spec(20, "[comms]\nradius = 0.0")
    out = tmp_path / "d.npz"
    assert cli.main(["solve", str(spec), "--distributed", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    assert "external 0 sent / 0 received" in text
    z = np.load(out)
    assert z["messages_external"].tolist() == [0, 0] and z["bytes_external"].tolist() == [0, 0]
    assert z["messages_internal"].min() > 0 and int(z["outer_steps"]) == int(z["iterations"])
    loaded = ub.load_spec(spec)
    for i, rob in enumerate(loaded.robots):  # out of range: each robot plans alone
        one = dataclasses.replace(loaded, robots=(rob,), collisions=False)
        alone = solve_gtsam(ub.compile_spec(one), spec=one, covariances=False)
        np.testing.assert_allclose(z["x"][i], alone.stack("x")[0], atol=1e-8)


def test_a_bad_comms_key_is_one_line_exit_2(tmp_path, capsys):
    from unigbp_bench.studies import find_spec

    spec = tmp_path / "bad.toml"
    spec.write_text(find_spec("exp3").read_text() + "\n[comms]\nfailure_rate = 1.5\n")
    assert cli.main(["solve", str(spec), "--distributed"]) == 2
    err = capsys.readouterr().err.strip()
    assert err == "error: bad.toml: comms.failure_rate: must be in [0, 1], got 1.5"


def test_collision_factors_appear_as_robots_come_in_range():
    """Four robots 4.2 m from their neighbours at the start, radius 4 m: nobody in range, no message; as
    they close in on the middle every robot has all three others in range."""
    spec = dataclasses.replace(study.circle_swap_spec(4), duration=1.6)
    run = run_controller(spec, "gbp", LoopSettings(window=8, iters=2, comms=CommsSettings(radius=4.0)), seed=0)
    nb = run.comms["neighbours"]
    assert nb[0].tolist() == [0, 0, 0, 0] and run.comms["messages_external"][0].sum() == 0
    assert nb[-1].tolist() == [3, 3, 3, 3] and np.all(run.comms["messages_external"][-1] > 0)
    p = run.x_true[:, :, :2]
    gap = np.linalg.norm(p[:, None] - p[None], axis=-1)
    for k in range(nb.shape[0]):  # the count is the k-d tree's on the true positions of that step
        assert nb[k].tolist() == [int(np.sum(gap[i, :, k] <= 4.0) - 1) for i in range(4)]
