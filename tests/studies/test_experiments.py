"""The closed-loop studies (exp1..exp3): the plant equation and every metric recomputed from
trajectories.npz, the labelled carry ablation, and serial = parallel runs."""

import csv

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench.control import CARRIES, n_steps, references
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.metrics import METRICS


@pytest.fixture(scope="module")
def exp3_study(tmp_path_factory):
    out = tmp_path_factory.mktemp("study")
    assert cli.main(["study", "exp3", "--seeds", "1", "--out", str(out)]) == 0
    return out / "exp3"


@pytest.mark.slow
def test_plant_equation_holds_on_the_true_states(exp3_study):
    spec = load_spec("exp3")
    z = np.load(exp3_study / "trajectories.npz")
    assert spec.noise.process_std.max() == 0.0
    for c in ("gbp", "lqr", "dlqr", "modular"):
        x, u = z[f"{c}_x_true"], z[f"{c}_u"]
        assert x.shape == (2, n_steps(spec) + 1, 4) and u.shape == (2, n_steps(spec), 2)
        np.testing.assert_allclose(x[:, 1:], x[:, :-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-9, rtol=0)
        np.testing.assert_array_equal(x[:, 0], [r.start for r in spec.robots])


@pytest.mark.slow
def test_metrics_recomputed_from_trajectories(exp3_study):
    spec = load_spec("exp3")
    z = np.load(exp3_study / "trajectories.npz")
    rows = list(csv.DictReader((exp3_study / "metrics.csv").open()))
    np.testing.assert_allclose(z["ref"], references(spec, n_steps(spec)))
    dt = spec.dt
    for row in rows:
        c, i = row["controller"], int(row["robot"]) - 1
        x, u, xe = z[f"{c}_x_true"], z[f"{c}_u"], z[f"{c}_x_est"]
        e = np.hypot(*(x[i, :, :2] - z["ref"][i, :, :2]).T)
        d = np.hypot(*(x[1 - i, :, :2] - x[i, :, :2]).T)
        expect = {"rmse": np.sqrt(np.mean(e ** 2)), "max_error": e.max(), "iae": e.sum() * dt,
                  "total_effort": np.hypot(*u[i].T).sum() * dt, "avg_effort": np.hypot(*u[i].T).mean(),
                  "min_distance": d.min(), "time_below_r_star": np.sum(d < 1.32) * dt,
                  "estimate_rmse": np.sqrt(np.mean(np.sum((xe[i, :, :2] - x[i, :, :2]) ** 2, axis=1))),
                  "velocity_estimate_rmse": np.sqrt(np.mean(np.sum((xe[i, :, 2:] - x[i, :, 2:]) ** 2, axis=1))),
                  "plan_rmse": np.sqrt(np.mean(np.sum((z[f"{c}_plan"][i, 1:, :2] - x[i, 1:, :2]) ** 2, axis=1))),
                  "path_length": np.hypot(*np.diff(x[i, :, :2], axis=0).T).sum(),
                  "collision_events": np.sum(np.diff(np.r_[0, (d < 1.2).astype(int)]) == 1)}
        v = np.diff(x[i, :, :2], axis=0) / dt  # log dimensionless jerk, written out longhand
        jerk = (v[2:] - 2 * v[1:-1] + v[:-2]) / dt ** 2
        T = dt * (len(x[i]) - 1)
        expect["ldlj"] = -np.log(T ** 3 / np.max(np.hypot(*v.T)) ** 2 * np.sum(jerk ** 2) * dt)
        for key, value in expect.items():
            assert float(row[key]) == pytest.approx(value, rel=1e-12, abs=1e-12), (c, key)
        assert set(METRICS) <= set(row)
        # the planners iterate (GBP: 2 Gauss-Newton steps of cluster at least; GTSAM likewise), the LQRs do not
        its = float(row["iterations_per_step"])
        assert its >= 1.0 if c in ("gbp", "modular") else np.isnan(its), (c, its)
    gbp_min = min(float(r["min_distance"]) for r in rows if r["controller"] == "gbp")
    lqr_min = min(float(r["min_distance"]) for r in rows if r["controller"] == "lqr")
    modular_min = min(float(r["min_distance"]) for r in rows if r["controller"] == "modular")
    assert gbp_min > 2 * spec.weights.robot_radius, "GBP planning keeps the robots apart"
    assert modular_min > 2 * spec.weights.robot_radius, "so does the modular planner -> KF -> LQR stack"
    assert all(float(r["collision_events"]) == 0 for r in rows if r["controller"] in ("gbp", "modular"))
    assert all(float(r["collision_events"]) >= 1 for r in rows if r["controller"] == "lqr")
    assert lqr_min < 2 * spec.weights.robot_radius, "the LQR tracks the crossing lines into each other"
    md = (exp3_study / "metrics.md").read_text()
    for fig in ("trajectories", "inputs", "error", "distance", "closest_approach"):
        assert (exp3_study / f"{fig}.png").stat().st_size > 0 and f"{fig}.png" in md


@pytest.mark.slow
def test_study_carry_belief_is_the_labelled_ablation(tmp_path):
    """`study --carry belief` runs the ablation and says so; its velocity estimate is far worse than the
    default's and than the Kalman filter's on the same noise (position-only sensor)."""
    vel = {}
    for carry in CARRIES:
        out = tmp_path / carry
        assert cli.main(["study", "exp1", "--seeds", "1", "--duration", "3", "--carry", carry, "--out", str(out),
                         "--set", 'model.sensor="position"']) == 0
        rows = list(csv.DictReader((out / "exp1" / "metrics.csv").open()))
        vel[carry] = max(float(r["velocity_estimate_rmse"]) for r in rows if r["controller"] == "gbp")
        kf = max(float(r["velocity_estimate_rmse"]) for r in rows if r["controller"] == "lqr")  # same each run
        assert ("**ablation**" in (out / "exp1" / "metrics.md").read_text()) == (carry == "belief")
    assert vel["belief"] > 5 * vel["past"] and vel["belief"] > 5 * kf


@pytest.mark.slow
@pytest.mark.parametrize("name, rows", [("exp3", 8), ("exp1", 8)])
def test_study_in_parallel_writes_the_serial_tables(tmp_path, name, rows):
    """Every (seed, controller) run is seeded: a pool of 2 workers gives the serial run's metrics, every
    digit, but for the wall times; exp1's noise-free T2 check (in a thread beside the pool) too."""
    tables, equivalence = {}, {}
    for jobs in ("1", "2"):
        out = tmp_path / jobs
        assert cli.main(["study", name, "--seeds", "2", "--duration", "1", "--jobs", jobs, "--out", str(out)]) == 0
        tables[jobs] = [{k: v for k, v in r.items() if not k.startswith("seconds_per_step")}
                        for r in csv.DictReader((out / name / "metrics.csv").open())]
        eq = out / name / "equivalence.json"
        equivalence[jobs] = eq.read_text() if eq.exists() else None
    assert tables["1"] == tables["2"] and len(tables["1"]) == rows
    assert equivalence["1"] == equivalence["2"] and (equivalence["1"] is not None) == (name == "exp1")


@pytest.mark.slow
def test_studies_in_one_batch_write_the_tables_of_each_study_alone(tmp_path):
    """`study exp1 exp3` hands both studies' runs to a pool of 2 as one batch: each study writes the
    tables it writes when run alone in this process, every digit but the wall times (exp1's tuned dlqr
    and noise-free T2 check included)."""
    def tables(root, name):
        rows = [{k: v for k, v in r.items() if not k.startswith("seconds_per_step")}
                for r in csv.DictReader((root / name / "metrics.csv").open())]
        eq = root / name / "equivalence.json"
        return rows, eq.read_text() if eq.exists() else None

    batch = tmp_path / "batch"
    assert cli.main(["study", "exp1", "exp3", "--seeds", "1", "--duration", "1", "--jobs", "2", "--out",
                     str(batch)]) == 0
    for name, rows in (("exp1", 8), ("exp3", 8)):
        alone = tmp_path / name
        assert cli.main(["study", name, "--seeds", "1", "--duration", "1", "--jobs", "1", "--out", str(alone)]) == 0
        assert tables(batch, name) == tables(alone, name) and len(tables(alone, name)[0]) == rows
    assert tables(batch, "exp1")[1] is not None
