"""`study PATH.toml`: any spec in closed loop, every controller scored against the reference it followed."""

import csv
import dataclasses

import numpy as np
import pytest
import tomli_w

from unigbp_bench import cli
from unigbp_bench.control import CONTROLLERS, LoopSettings, n_steps, noise_free, references, run_controller
from unigbp_bench.spec import load_spec

GOALS = [(4.0, 0.0), (0.0, 4.0), (-4.0, -4.0)]


def goal_spec(tmp_path, duration=3.0):
    doc = {"name": "three-goals", "mode": "planning", "collisions": False,
           "time": {"dt": 0.1, "horizon": 20, "duration": duration},
           "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0]},
           "robots": [{"start": [0.0, 0.0, 0.0, 0.0], "goal": list(GOALS[0])},
                      {"start": [0.0, 0.0 + 1.5, 0.0, 0.0], "goal": list(GOALS[1])},
                      {"start": [1.5, 1.5, 0.0, 0.0], "goal": list(GOALS[2])}]}
    path = tmp_path / "three_goals.toml"
    path.write_text(tomli_w.dumps(doc))
    return path


def test_goal_reference_does_not_depend_on_the_look_ahead(tmp_path):
    spec = load_spec(goal_spec(tmp_path))
    K = n_steps(spec)
    short, long = references(spec, K), references(spec, K + 80)
    np.testing.assert_array_equal(long[:, :K + 1], short)
    # the run-long line: start at k = 0, goal at k = K (zero velocity), held there afterwards
    np.testing.assert_allclose(short[:, -1, :2], GOALS, atol=1e-12)
    np.testing.assert_allclose(long[:, K:, 2:], 0.0, atol=1e-12)
    np.testing.assert_allclose(np.diff(short[:, :, :2], axis=1) / spec.dt, short[:, :-1, 2:], atol=1e-12)


@pytest.mark.parametrize("controller", CONTROLLERS)
def test_every_controller_is_scored_against_the_reference_it_followed(tmp_path, controller):
    spec = noise_free(load_spec(goal_spec(tmp_path)))
    s = LoopSettings(window=10, iters=None)
    run = run_controller(spec, controller, s, seed=0)
    ref = references(spec, n_steps(spec))
    np.testing.assert_array_equal(run.ref, ref)
    # following that reference, every controller ends near its goal at t = duration (before the fix the
    # LQR baselines followed a line stretched over K + N + 1 steps: 40 % of the way at the end)
    end = np.linalg.norm(run.x_true[:, -1, :2] - np.array(GOALS), axis=1)
    travel = np.linalg.norm(np.array(GOALS) - np.array([r.start[:2] for r in spec.robots]), axis=1)
    assert np.all(end < 0.25 * travel), end


@pytest.mark.slow
def test_study_on_a_spec_path_writes_the_stem_folder(tmp_path):
    path = goal_spec(tmp_path, duration=1.0)
    out = tmp_path / "out"
    assert cli.main(["study", str(path), "exp1", "--seeds", "2", "--duration", "0.5", "--out", str(out)]) == 0
    folder = out / "three_goals"
    spec = dataclasses.replace(load_spec(path), duration=0.5)
    z = np.load(folder / "trajectories.npz")
    rows = list(csv.DictReader((folder / "metrics.csv").open()))
    assert {r["controller"] for r in rows} == {*CONTROLLERS, "modular"} and len(rows) == 4 * 3
    np.testing.assert_allclose(z["ref"], references(spec, n_steps(spec)))
    for c in (*CONTROLLERS, "modular"):  # a planning spec also runs the modular planner -> KF -> LQR stack
        assert z[f"{c}_x_true"].shape == z[f"{c}_plan"].shape == (3, n_steps(spec) + 1, 4)
        assert np.isfinite([float(r["rmse"]) for r in rows if r["controller"] == c]).all()
    for f in ("metrics.md", "trajectories.png", "distance.png"):
        assert (folder / f).stat().st_size > 0
    assert (out / "exp1" / "metrics.csv").exists()


def test_study_refuses_a_bad_spec_before_running_any(tmp_path, capsys):
    bad = tmp_path / "bad.toml"
    bad.write_text('mode = "planning"\n[time]\ndt = -1\nhorizon = 3\n')
    assert cli.main(["study", "exp3", str(bad), "--out", str(tmp_path / "o")]) == 2
    err = capsys.readouterr().err.strip()
    assert err.count("\n") == 0 and "bad.toml" in err and "time.dt" in err
    assert not (tmp_path / "o" / "exp3").exists()


def test_arrival_time_and_path_length_by_hand():
    from unigbp_bench.studies.metrics import ARRIVAL_TOL, planning_metrics

    dt, K = 0.5, 10
    goal = np.array([3.0, 4.0])
    frac = np.minimum(np.arange(K + 1) / 6, 1.0)[:, None]  # straight to the goal in 6 steps, then still
    x = np.hstack([goal * frac, np.zeros((K + 1, 2))])
    ref = np.hstack([np.tile(goal, (K + 1, 1)), np.zeros((K + 1, 2))])
    m = planning_metrics(x, x, ref, dt)
    assert m["path_length"] == pytest.approx(5.0, rel=1e-12)
    assert m["plan_rmse"] == 0.0
    # the last step farther than ARRIVAL_TOL is step 5 (1/6 of 5 m away), so it arrives at step 6
    assert 5.0 / 6 > ARRIVAL_TOL and m["arrival_time"] == pytest.approx(6 * dt)
    x_late = x.copy()
    x_late[-1, 0] += 2 * ARRIVAL_TOL  # leaves again at the very end: has not arrived
    assert np.isnan(planning_metrics(x_late, x, ref, dt)["arrival_time"])
    moving = ref.copy()
    moving[:, 2] = 1.0  # a reference still moving at the end (a circle): no arrival defined
    assert np.isnan(planning_metrics(x, x, moving, dt)["arrival_time"])


@pytest.mark.slow
def test_study_on_a_scalar_system_with_sparse_measurements(tmp_path):
    doc = {"name": "scalar", "mode": "tracking", "time": {"dt": 0.1, "horizon": 10, "duration": 1.0,
                                                          "measurement_period": 2},
           "model": {"type": "linear", "A": [[-0.2]], "B": [[1.0]]},
           "weights": {"Q": [5.0], "R": [1.0]}, "noise": {"measurement_cov": [[1e-3]]},
           "robots": [{"start": [0.0], "reference": {"type": "state", "value": [1.0]}},
                      {"start": [2.0], "reference": {"type": "state", "value": [-1.0]}}]}
    path = tmp_path / "scalar.toml"
    path.write_text(tomli_w.dumps(doc))
    out = tmp_path / "out"
    assert cli.main(["study", str(path), "--seeds", "1", "--out", str(out)]) == 0
    z = np.load(out / "scalar" / "trajectories.npz")
    spec = load_spec(path)
    for c in CONTROLLERS:
        x, u = z[f"{c}_x_true"], z[f"{c}_u"]
        assert x.shape == (2, 11, 1)
        np.testing.assert_allclose(x[:, 1:], x[:, :-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-12)
    assert (out / "scalar" / "trajectories.png").stat().st_size > 0


def test_a_spec_file_named_like_a_shipped_study_gets_its_own_folder(tmp_path):
    from unigbp_bench.studies import shipped_specs
    from unigbp_bench.studies.experiments import study_config

    local = tmp_path / "exp1.toml"
    local.write_text(shipped_specs()["exp1"].read_text())
    assert study_config("exp1")[0] == "exp1"
    folder, _, spec = study_config(str(local))
    assert folder == "exp1-file" and spec.name == study_config("exp1")[2].name
