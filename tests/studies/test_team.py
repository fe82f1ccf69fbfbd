"""Scenarios by name (generated specs, written and read back) and the team study's pieces."""

import math

import numpy as np
import pytest

from unigbp_bench.cli import main
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.comms import circle_swap_spec
from unigbp_bench.studies.scenarios import scenario_spec, scenario_toml
from unigbp_bench.studies.team import check_claims, slope


def test_the_circle_written_as_toml_reads_back_as_the_generated_spec(tmp_path):
    f = tmp_path / "c.toml"
    f.write_text(scenario_toml("circle", 6))
    spec = load_spec(f)
    assert spec.fingerprint() == scenario_spec("circle", 6).fingerprint()
    starts = np.array([r.start for r in spec.robots])
    # gbpplanner's circle: radius 50 m, at rest, antipodal goals, r* = 2.2 x robot radius 1 m
    assert np.allclose(np.linalg.norm(starts[:, :2], axis=1), 50.0) and np.all(starts[:, 2:] == 0)
    assert np.allclose([r.reference.end for r in spec.robots], -starts[:, :2])
    assert spec.weights.robot_radius == 1.0 and math.isclose(spec.weights.safety_radius, 2.2)
    a = np.arctan2(starts[:, 1], starts[:, 0]) % (2 * np.pi)
    assert np.allclose(np.sort(a), 2 * np.pi * np.arange(6) / 6)
    assert math.isclose(spec.duration, 100.0 / 10.0 + 4.0)


def test_a_start_speed_points_at_the_centre():
    spec = scenario_spec("circle", 4, start_speed=3.0)
    for r in spec.robots:
        assert np.allclose(r.start[2:], -3.0 * r.start[:2] / np.linalg.norm(r.start[:2]))


def test_the_circle_swap_by_name_is_the_comms_studys():
    assert scenario_spec("circle-swap", 8).fingerprint() == circle_swap_spec(8).fingerprint()


@pytest.mark.parametrize("args, text", [(("circle", 8, "gbp"), "formulation"), (("ring", 8), "scenario"),
                                        (("circle", 1), "at least 2")])
def test_bad_scenarios_are_refused(args, text):
    with pytest.raises(ValueError, match=text):
        scenario_spec(*args)


@pytest.mark.parametrize("name, speed", [("circle", 10.0), ("circle-swap", 2.0)])
def test_the_gbpplanner_formulation_of_a_scenario(name, speed, tmp_path):
    """gbpplanner's window on the same robots: 15 state variables over 40 steps (gaps growing 1..5),
    constant velocity, the horizon prior at the scenario's speed, d_s = 2.2 robot radii; the run is two
    horizons longer; written as TOML it reads back as the generated spec."""
    paper, gbp = scenario_spec(name, 6), scenario_spec(name, 6, "gbpplanner")
    f = tmp_path / "g.toml"
    f.write_text(scenario_toml(name, 6, "gbpplanner"))
    assert load_spec(f).fingerprint() == gbp.fingerprint() != paper.fingerprint()
    assert gbp.horizon == 40 and gbp.dt == paper.dt == 0.2
    assert gbp.planner.variable_steps(40).tolist() == [0, 1, 2, 3, 5, 7, 9, 12, 15, 18, 22, 26, 30, 35, 40]
    assert gbp.planner.dynamics == "constant_velocity" and gbp.planner.horizon_prior
    assert gbp.planner.max_speed == speed
    assert math.isclose(gbp.hinge_distance(), 2.2 * gbp.weights.robot_radius)
    assert math.isclose(gbp.duration, paper.duration + 2 * 40 * 0.2)
    assert [r.start.tolist() for r in gbp.robots] == [r.start.tolist() for r in paper.robots]


def test_init_scenario_writes_a_spec_the_loader_reads(tmp_path, capsys):
    f = tmp_path / "c32.toml"
    assert main(["init", "--scenario", "circle", "--robots", "32", str(f)]) == 0
    assert load_spec(f).n_robots == 32
    g = tmp_path / "g8.toml"
    assert main(["init", "--scenario", "circle-swap", "--robots", "8", "--formulation", "gbpplanner", str(g)]) == 0
    assert load_spec(g).fingerprint() == scenario_spec("circle-swap", 8, "gbpplanner").fingerprint()
    assert main(["init", "--scenario", "circle", "--robots", "1", str(tmp_path / "x.toml")]) == 2
    assert "at least 2 robots" in capsys.readouterr().err


def test_the_exchanges_per_outer_step_reach_the_network():
    """``exchanges``: each outer step of the distributed controller sends the hinge messages that many times.
    Three robots within the comms radius keep the same hinges, so twice the exchanges are exactly twice the
    external bytes per robot and step (the transport's count); the centralised controller has no network."""
    from dataclasses import replace

    from unigbp_bench.studies.team import loop_settings, team_run

    spec = replace(scenario_spec("circle-swap", 3, "gbpplanner"), duration=0.4)
    assert loop_settings("distributed", spec, exchanges=3)[1].comms.external_iters == 3
    assert loop_settings("centralised", spec, exchanges=3)[1].comms is None
    one, two = (team_run(spec, "distributed", 0, 0.0, 20.0, 2, exchanges=k) for k in (1, 2))
    assert one["bytes_external_per_robot_step"] > 0
    assert two["bytes_external_per_robot_step"] == 2 * one["bytes_external_per_robot_step"]


def test_slope_is_the_power_law_exponent():
    n = np.array([8, 16, 32, 64, 128])
    assert math.isclose(slope(n, 0.003 * n ** 1.5), 1.5, rel_tol=1e-12)


def test_claims_read_the_worst_run_and_the_largest_ratio():
    rows = [{"controller": "distributed", "collisions": c} for c in (0, 2, 0)]
    summary = [{"robots": 8, "controller": "distributed", "makespan": 13.0, "seconds_per_step": 0.1},
               {"robots": 8, "controller": "exact", "makespan": 10.0, "seconds_per_step": 0.5},
               {"robots": 64, "controller": "distributed", "makespan": 20.0, "seconds_per_step": 0.8}]
    safety, makespan, k, at64 = check_claims(rows, summary, dt=0.2)
    assert safety["largest"] == 2 and safety["holds"] is False
    assert makespan["largest"] == "1.300 at R = 8" and makespan["holds"] is False
    assert math.isclose(float(k["largest"]), math.log(8) / math.log(8), rel_tol=1e-3) and k["holds"] is True
    assert at64["largest"] == "0.800" and at64["holds"] is False


@pytest.mark.slow
def test_study_team_writes_its_table_and_claims(tmp_path, capsys):
    """Two robots too far apart to meet: no collisions; every controller ran, every claim printed."""
    assert main(["study", "team", "--max-robots", "4", "--seeds", "1", "--duration", "0.4", "--out",
                 str(tmp_path)]) in (0, 1)
    out = capsys.readouterr().out
    assert out.count("team: ") >= 5 and "tolerance 0: holds" in out
    rows = (tmp_path / "team" / "team.csv").read_text().splitlines()
    assert len(rows) == 1 + 3  # a header, one run per controller
    md = (tmp_path / "team" / "team.md").read_text()
    assert "Patwardhan" in md and "could not reach" in md and (tmp_path / "team" / "team_vs_size.png").exists()


@pytest.mark.slow
def test_study_team_runs_the_gbpplanner_formulation(tmp_path, capsys):
    """--formulation gbpplanner: the runs are of gbpplanner's window (15 state variables), every controller;
    --iters sets the GBP controllers' per-step budget (the exact MAP's Gauss-Newton steps are its own)."""
    import csv

    assert main(["study", "team", "--max-robots", "4", "--seeds", "1", "--duration", "0.4", "--formulation",
                 "gbpplanner", "--iters", "3", "--out", str(tmp_path)]) in (0, 1)
    assert "tolerance 0: holds" in capsys.readouterr().out
    rows = list(csv.DictReader((tmp_path / "team" / "team.csv").read_text().splitlines()))
    assert len(rows) == 3 and all(r["formulation"] == "gbpplanner" for r in rows)
    its = {r["controller"]: float(r["iterations_per_step"]) for r in rows}
    # 3 iterations in each of 3 windows (steps 0, 1 and the last state's) over 2 control steps
    assert its["distributed"] == its["centralised"] == 3 * 3 / 2
    md = (tmp_path / "team" / "team.md").read_text()
    assert "gbpplanner formulation" in md and "15 state variables" in md and "3 outer steps" in md


def test_the_failure_sweep_prints_table_2_beside_ours(tmp_path, capsys):
    """Two failure rates on a small team cut short: one row per (gamma, seed), their collisions beside ours."""
    from unigbp_bench.studies.team import PUBLISHED_FAILURE_COLLISIONS, run_failures

    assert PUBLISHED_FAILURE_COLLISIONS[0.8] == 0.0 and PUBLISHED_FAILURE_COLLISIONS[0.9] == 1.6
    assert run_failures(tmp_path, seeds=1, gammas=(0.0, 0.9), robots=3, scenario="circle-swap", duration=0.4,
                        progress=False) == 0
    out = capsys.readouterr().out
    assert "gamma 0: collisions 0 (worst 0), published 0.0" in out and "published 1.6" in out
    rows = (tmp_path / "team" / "failures.csv").read_text().splitlines()
    assert len(rows) == 1 + 2
    md = (tmp_path / "team" / "failures.md").read_text()
    assert "Table 2" in md and "Patwardhan" in md and "gbpplanner formulation" in md


def test_the_radius_sweep_prints_table_1_beside_ours(tmp_path, capsys):
    """Two radii on a small team cut short: one row per (radius, seed) with that radius, their ranges beside
    ours; a radius that reaches no other robot sends no external byte, one that reaches every robot does."""
    import csv

    from unigbp_bench.studies.team import PUBLISHED, PUBLISHED_RADII, TABLE1_RADII, run_radii

    assert PUBLISHED["table1"]["makespan"] == (12.0, 14.8) and set(PUBLISHED_RADII) == set(TABLE1_RADII)
    assert min(v[0] for v in PUBLISHED_RADII.values()) == 12.0 and max(v[0] for v in PUBLISHED_RADII.values()) == 14.8
    assert run_radii(tmp_path, seeds=1, radii=(0.5, 100.0), robots=3, scenario="circle-swap", duration=0.4,
                     overrides=("weights.sigma_collision=0.005",), progress=False) == 0
    out = capsys.readouterr().out
    assert "radius 0.5 m:" in out and "radius 100 m:" in out and "(published 12 to 14.8)" in out  # no radius of theirs
    rows = list(csv.DictReader((tmp_path / "team" / "radii.csv").read_text().splitlines()))
    assert [float(r["radius"]) for r in rows] == [0.5, 100.0] and all(float(r["gamma"]) == 0 for r in rows)
    bytes_ = [float(r["bytes_external_per_robot_step"]) for r in rows]
    assert bytes_[0] == 0 and bytes_[1] > 0
    md = (tmp_path / "team" / "radii.md").read_text()
    assert "Table 1" in md and "Patwardhan" in md and "-9.02 to -8.38" in md  # the range: no radius of theirs
    assert "(sigma 0.005)" in md and "Spec overrides: `weights.sigma_collision=0.005`" in md


def test_study_team_takes_one_published_sweep(tmp_path, capsys):
    from unigbp_bench.cli import main

    assert main(["study", "team", "--failures", "--radii", "--out", str(tmp_path)]) == 2
    assert "--failures or --radii" in capsys.readouterr().err


@pytest.mark.parametrize("argv, text", [
    (["exp1", "--iters", "5"], "--iters is for study team alone"),
    (["exp1", "--formulation", "paper"], "--formulation is for study team alone"),
    (["exp1", "--failures"], "--failures is for study team alone"),
    (["exp1", "--radii"], "--radii is for study team alone"),
    (["exp1", "--scenario", "circle"], "--scenario is for study team alone"),
    (["exp1", "--max-robots", "4"], "--max-robots is for study team and study comms alone"),
    (["exp1", "--spec", "exp2"], "--spec is for study comms alone"),
    (["comms", "--iters", "3"], "--iters is for study team alone"),
    (["comms", "--exchanges", "3"], "--exchanges is for study team alone"),
    (["team", "--exchanges", "0"], "--exchanges"),
    (["team", "--exchanges", "1001"], "--exchanges: at most 1000 per outer step"),
    (["comms", "--jobs", "2"], "study comms takes no --jobs"),
    (["team", "exp1"], "run on their own"),
    (["team", "--carry", "belief"], "study team takes no --carry"),
    (["team", "--radii", "--max-robots", "4"], "--max-robots is for the team-size sweep"),
    (["team", "--set", "comms.radius=5"], "--set comms.radius=5: study team sets the network itself"),
    (["team", "--duration", "1000000"], "--duration: 1e+06 s"),
    (["team", "--failures", "--set", "weights.sigma_collision=-1"], "--set weights.sigma_collision=-1"),
])
def test_study_options_a_study_would_ignore_are_refused(argv, text, tmp_path, capsys):
    """An option the named study would not read, or a bad --set or --duration of study team, is one line (exit 2)
    before anything is written, not silently ignored."""
    from unigbp_bench.cli import main

    out = tmp_path / "out"
    assert main(["study", *argv, "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert text in err and err.count("\n") == 1 and "Traceback" not in err
    assert not out.exists()


@pytest.mark.parametrize("sweep", ["--failures", "--radii"])
def test_study_team_passes_its_options_to_the_published_sweeps(sweep, tmp_path, monkeypatch):
    """--iters, --exchanges, --set, --scenario, --formulation and --duration reach run_failures / run_radii."""
    from unigbp_bench.studies import team

    seen = {}
    name = "run_failures" if sweep == "--failures" else "run_radii"
    monkeypatch.setattr(team, name, lambda out, **kw: seen.update(kw) or 0)
    assert main(["study", "team", sweep, "--iters", "7", "--exchanges", "3", "--set", "weights.sigma_collision=0.005",
                 "--scenario", "circle-swap", "--formulation", "paper", "--duration", "2", "--out", str(tmp_path)]) == 0
    assert seen["iters"] == 7 and seen["exchanges"] == 3 and seen["overrides"] == ("weights.sigma_collision=0.005",)
    assert seen["scenario"] == "circle-swap" and seen["formulation"] == "paper" and seen["duration"] == 2.0


def test_scenario_overrides_change_the_spec_and_a_bad_one_is_named():
    """--set on a generated scenario: the value reaches the spec; a bad key or value is refused naming the --set."""
    from unigbp_bench.spec import SpecError

    spec = scenario_spec("circle-swap", 4, "gbpplanner", overrides=("weights.sigma_collision=0.005",))
    assert spec.weights.sigma_collision == 0.005 and scenario_spec("circle-swap", 4).weights.sigma_collision == 0.01
    with pytest.raises(SpecError, match=r"--set weights\.sigma_collision=-1.*sigma_collision"):
        scenario_spec("circle-swap", 4, overrides=("weights.sigma_collision=-1",))


def test_study_team_refuses_a_bad_set_in_one_line(tmp_path, capsys):
    from unigbp_bench.cli import main

    assert main(["study", "team", "--set", "weights.no_such_key=1", "--out", str(tmp_path / "out")]) == 2
    err = capsys.readouterr().err
    assert "--set weights.no_such_key=1" in err and err.count("\n") == 1 and "Traceback" not in err
    assert not (tmp_path / "out").exists()
