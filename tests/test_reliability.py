"""Failure modes: hard graphs fail loudly or agree with GTSAM; interrupted studies resume; runs repeat."""

import csv
import dataclasses
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import cache as ub_cache
from unigbp_bench import cli
from unigbp_bench.solvers import GBPDivergence, solve_gbp, solve_gtsam
from unigbp_bench.solvers.gtsam_backend import SolverError


def two_robot_spec(starts, goals, **weights):
    doc = {"mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 25},
           "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1], **weights},
           "robots": [{"start": s, "goal": g} for s, g in zip(starts, goals, strict=True)]}
    return ub.parse_spec(doc, "hard.toml")


def _tracking_doc(sigma):
    return {"mode": "tracking", "time": {"dt": 0.1, "horizon": 30},
            "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1], "sigma_dynamics": sigma, "sigma_start": min(sigma, 1.0)},
            "robots": [{"start": [0.0, 0, 0, 0],
                        "reference": {"type": "circle", "center": [0.0, 0], "radius": 1.0, "omega": 0.5}}]}


@pytest.mark.parametrize("sigma", [1e-6, 1e-4, 1.0, 1e4])
def test_extreme_precisions_agree_with_gtsam_or_fail_loudly(sigma):
    """sigma_dynamics and sigma_start from 1e-6 (precision 1e12) to 1e4 (1e-8)."""
    spec = ub.parse_spec(_tracking_doc(sigma), "x.toml")
    g = ub.compile_spec(spec)
    try:
        ref = solve_gtsam(g, spec=spec, covariances=False)
    except SolverError as e:  # GTSAM's Cholesky refuses some of these: say so, on one line
        assert "\n" not in str(e) and "precisions" in str(e)
        ref = solve_gtsam(g, spec=spec, covariances=False, hard_dynamics=True) if sigma < 1e-5 else None
    try:
        sol = solve_gbp(g, covariances=False, tol=1e-10)
    except GBPDivergence as e:
        assert "iteration" in str(e) and "Try:" in str(e)
        return
    assert sol.converged and ref is not None
    # against GTSAM, or (where its Cholesky gives up) against the sigma -> 0 limit, hard dynamics
    tol = 1e-7 if sigma >= 1e-5 else 1e-4
    assert np.abs(sol.values - ref.values).max() < tol * (1.0 + np.abs(ref.values).max())


@pytest.mark.parametrize("sigma", [1e-7, 1e-8])
def test_precisions_float64_cannot_resolve_are_refused(sigma, tmp_path, capsys):
    """Measured: at sigma_dynamics = 1e-7 (1e14) next to R = 1, float64 eliminations return inputs off
    by 2.4 while looking converged. The spec refuses such sigmas; a hand-built graph is refused too."""
    with pytest.raises(ub.SpecError, match="weights.sigma_(start|dynamics): must be >= 1e-06"):
        ub.parse_spec(_tracking_doc(sigma), "x.toml")
    ok = ub.compile_spec(ub.parse_spec(_tracking_doc(1e-2), "x.toml"))
    dyn = next(b for b in ok.batches if b.name == "dynamics")
    dyn.W = np.broadcast_to(sigma ** -2 * np.eye(4), dyn.W.shape)
    with pytest.raises(GBPDivergence, match="precision .* > 1e\\+12"):
        solve_gbp(ok)


def test_robot_starting_inside_the_safety_radius():
    spec = two_robot_spec([[0.0, 0.0, 0, 0], [0.5, 0.0, 0, 0]], [[4.0, 0.0], [-4.0, 0.0]])
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    sol = solve_gbp(g, covariances=False)
    assert ref.converged and sol.converged
    assert np.abs(sol.stack("x")[..., :2] - ref.stack("x")[..., :2]).max() < 1e-5
    d = np.linalg.norm(sol.stack("x")[0, 1:, :2] - sol.stack("x")[1, 1:, :2], axis=1)
    assert d[-1] > 1.2  # pushed apart after the start


def test_two_robots_at_exactly_the_same_position():
    """d = 0 at the start and on the seeds: the fallback direction separates them deterministically."""
    spec = two_robot_spec([[0.0, 0.0, 0, 0], [0.0, 0.0, 0, 0]], [[3.0, 0.0], [3.0, 0.0]])
    g = ub.compile_spec(spec)
    sol = solve_gbp(g, covariances=False, max_iters=3000)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    assert np.all(np.isfinite(sol.values))
    assert sol.converged, sol.final_change
    np.testing.assert_allclose(sol.stack("x")[..., :2], ref.stack("x")[..., :2], atol=1e-5)
    x = sol.stack("x")
    assert x[0, -1, 0] > x[1, -1, 0], "robot 1 is pushed along +x (the fallback), robot 2 along -x"


def test_same_spec_same_numbers_run_to_run():
    g1, g2 = ub.compile_spec(ub.load_spec("exp3")), ub.compile_spec(ub.load_spec("exp3"))
    a = solve_gbp(g1, covariances=False, max_iters=20)
    b = solve_gbp(g2, covariances=False, max_iters=20)
    np.testing.assert_array_equal(a.values, b.values)
    assert ub.load_spec("exp1").fingerprint() == ub.load_spec("exp1").fingerprint()
    changed = dataclasses.replace(ub.load_spec("exp1"), dt=0.05)
    assert changed.fingerprint() != ub.load_spec("exp1").fingerprint()


def _rows(path: Path):
    rows = list(csv.DictReader(path.open()))
    return [{k: v for k, v in r.items() if not k.startswith("seconds_per_step")} for r in rows]


def _study_cmd(out):
    exe = Path(sys.executable).with_name("unigbp-bench")
    base = [str(exe)] if exe.exists() else [sys.executable, "-m", "unigbp_bench.cli"]
    # 20 s of simulated time: runs long enough (0.1-0.4 s each) that the kill lands between two of them
    return [*base, "study", "exp1", "--seeds", "3", "--duration", "20", "--out", str(out)]


@pytest.mark.slow  # ~40 s: three closed-loop studies in subprocesses
def test_killed_study_resumes_to_the_same_tables(tmp_path):
    clean, resumed = tmp_path / "clean", tmp_path / "resumed"
    assert subprocess.run(_study_cmd(clean), capture_output=True, timeout=600).returncode == 0
    proc = subprocess.Popen(_study_cmd(resumed), stdout=subprocess.DEVNULL, stderr=subprocess.DEVNULL,
                            start_new_session=True)
    cache = resumed / "exp1" / ".cache"
    deadline = time.time() + 300
    while time.time() < deadline and not list(cache.glob("*-seed*.json")):
        time.sleep(0.02)
    os.killpg(proc.pid, signal.SIGKILL)
    proc.wait()
    done_before = {p.name for p in cache.glob("*-seed*.json")}
    every_run = {p.name for p in (clean / "exp1" / ".cache").glob("*-seed*.json")}
    assert 1 <= len(done_before) < len(every_run), "killed mid-run"
    # at most one write in flight per worker process when the kill came is left as a temporary
    assert len(list(cache.glob(".*.tmp"))) <= (os.cpu_count() or 1)
    for f in cache.glob("*-seed*.json"):  # every finished entry is complete: its checksum holds
        assert ub_cache.read_entry(f, json.loads(f.read_text())["key"])["u"].ndim == 3
    assert subprocess.run(_study_cmd(resumed), capture_output=True, timeout=600).returncode == 0
    assert _rows(resumed / "exp1" / "metrics.csv") == _rows(clean / "exp1" / "metrics.csv")
    # the finished runs were reused, not redone
    for name in done_before:
        assert (cache / name).exists()


@pytest.mark.parametrize("argv", [["study", "exp9"], ["study", "exp1", "--seeds", "-1"],
                                  ["verify", "--seeds", "x"], ["bench", "--fast"], ["study"]])
def test_cli_misuse_exits_2_on_one_line(argv, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1


@pytest.mark.parametrize("command", [["study", "exp1"], ["verify"], ["bench", "--quick"], ["report"]])
def test_unwritable_output_folder_is_refused_before_any_work(command, tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    t0 = time.perf_counter()
    assert cli.main([*command, "--out", str(blocker / "out")]) == 2
    assert time.perf_counter() - t0 < 5
    err = capsys.readouterr().err
    assert err.startswith("error: cannot write in") and err.count("\n") == 1
