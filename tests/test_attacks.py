"""The attacks of issue 23, each a regression test: refused up front with one line and exit 2, or made correct;
interrupts stop with exit 130, no traceback and no worker left behind."""

import os
import signal
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench.cache import MISSING, load
from unigbp_bench.executor import default_jobs, interrupted, run_tasks
from unigbp_bench.limits import MAX_JOBS_PER_CORE, check_growth
from unigbp_bench.spec import load_spec, parse_spec
from unigbp_bench.studies.sweep import parse_grid, plan

BIN = str(Path(sys.executable).with_name("unigbp-bench"))


def refused(capsys, argv, *must):
    """``cli.main(argv)`` exits 2 with one line on stderr (no traceback) that holds every ``must``."""
    rc = cli.main(argv)
    err = capsys.readouterr().err.strip()
    assert rc == 2, err
    assert "\n" not in err and "Traceback" not in err
    for m in must:
        assert m in err, err
    return err


@pytest.fixture
def exp1_file(tmp_path):
    path = tmp_path / "my.toml"
    assert cli.main(["init", str(path)]) == 0
    return path


# ---------------------------------------------------------------- data lost or mislabelled


def test_two_specs_with_one_stem_into_one_out_are_refused(tmp_path, capsys, exp1_file):
    for d in ("a", "b"):
        (tmp_path / d).mkdir()
        (tmp_path / d / "foo.toml").write_text(exp1_file.read_text())
    err = refused(capsys, ["study", str(tmp_path / "a/foo.toml"), str(tmp_path / "b/foo.toml"), "--out",
                           str(tmp_path / "X")], "would both write", "foo/")
    assert "a/foo.toml" in err and "b/foo.toml" in err
    assert not (tmp_path / "X").exists(), "nothing written"


def test_set_with_a_line_break_is_refused_not_half_applied(capsys):
    refused(capsys, ["solve", "exp1", "--set", "time.horizon=10\n[weights]\nsigma_dynamics=1e-3"], "--set",
            "line break")


def test_grid_value_with_a_line_break_is_refused(capsys, tmp_path):
    refused(capsys, ["sweep", "exp1", "--grid", "time.horizon=10\n[weights]\nsigma_dynamics=1e-3",
                     "--out", str(tmp_path / "sw")], "--set", "line break")


def test_grid_duplicates_by_value_not_text(tmp_path):
    with pytest.raises(ValueError, match="given twice"):
        parse_grid(["time.horizon=10,10"])
    # a table and a key inside it cannot both be swept: each point would set time.horizon twice
    with pytest.raises(ValueError, match="overlaps"):
        parse_grid(["time={dt=0.1,horizon=10},{dt=0.1,horizon=20}", "time.horizon=20,30"])
    # two texts of one value give one spec: refused, not two rows of the same solve
    with pytest.raises(ValueError, match="give the same spec"):
        plan("exp1", parse_grid(["time.horizon=10,1_0"]), 1, "solve", out=tmp_path)


def test_sweep_what_study_runs_the_settings_of_study(tmp_path, exp1_file):
    from unigbp_bench.studies.experiments import study_config

    tasks = plan(str(exp1_file), parse_grid(["time.horizon=30,100"]), 1, "study", out=tmp_path)
    windows = [t.settings.window for t in tasks]
    assert windows == [30, 50]  # study: N = min(time.horizon, 50)
    assert windows[0] == study_config(str(exp1_file), ("time.horizon=30",))[1]["settings"].window
    # a shipped study runs its own window whatever time.horizon says: such a sweep would repeat one run
    with pytest.raises(ValueError, match="its own receding window"):
        plan("exp1", parse_grid(["time.horizon=50,100"]), 1, "study", out=tmp_path)


# ---------------------------------------------------------------- runaway or hang


def test_sweep_refuses_a_horizon_solve_refuses_before_starting(capsys, tmp_path):
    t = time.perf_counter()
    # the memory estimate or GTSAM's marginal limit (which one first depends on the memory free now)
    err = refused(capsys, ["sweep", "exp1", "--grid", "time.horizon=1000000", "--out", str(tmp_path / "sw")],
                  "4000002 variables", "--grid point time.horizon=1000000")
    assert "GiB" in err or "gtsam.Marginals" in err
    assert time.perf_counter() - t < 10
    assert not (tmp_path / "sw" / "tasks").exists()


def test_study_refuses_a_window_that_cannot_fit(capsys, tmp_path, exp1_file):
    text = exp1_file.read_text()
    many = "".join(f"\n[[robots]]\nstart = [{i}.0, 0.0, 0.0, 0.0]\nreference = {{ type = \"state\", value = "
                   f"[{i}.0, 5.0, 0.0, 0.0] }}\n" for i in range(1000))
    big = tmp_path / "big.toml"
    big.write_text(text[:text.index("[[robots]]")].replace('mode = "tracking"', 'mode = "planning"') + many)
    refused(capsys, ["study", str(big), "--seeds", "1", "--out", str(tmp_path / "o")], "GiB")


def test_comms_iterations_are_bounded(capsys):
    refused(capsys, ["solve", "exp1", "--distributed", "--set", "comms.internal_iters=1000000000"],
            "comms.internal_iters", "at most 1000")
    refused(capsys, ["solve", "exp1", "--set", "comms.external_iters=1001"], "comms.external_iters")


def test_jobs_are_bounded_at_a_multiple_of_the_cores(capsys, tmp_path):
    most = MAX_JOBS_PER_CORE * default_jobs()
    refused(capsys, ["sweep", "exp1", "--grid", "time.horizon=5,6", "--jobs", str(most + 1), "--out",
                     str(tmp_path / "sw")], f"at most {most}")


def test_a_grid_too_large_is_refused_before_planning(capsys, tmp_path):
    values = ",".join(str(i) for i in range(1, 1001))
    t = time.perf_counter()
    refused(capsys, ["sweep", "exp1", "--grid", f"time.horizon={values}", "--grid", f"noise.seed={values}",
                     "--out", str(tmp_path / "sw")], "1000000 grid points")
    assert time.perf_counter() - t < 5


def test_study_comms_bounds_and_ignored_options(capsys, tmp_path):
    refused(capsys, ["study", "comms", "--max-robots", "1000000000", "--out", str(tmp_path / "c")], "--max-robots")
    refused(capsys, ["study", "comms", "--set", "time.horizon=5", "--out", str(tmp_path / "c")], "--set")
    refused(capsys, ["study", "comms", "--duration", "3", "--out", str(tmp_path / "c")], "--duration")


def _returns_within(fn, seconds=10.0):
    box = []
    th = threading.Thread(target=lambda: box.append(fn()), daemon=True)
    th.start()
    th.join(seconds)
    assert box, f"still blocked after {seconds} s"
    return box[0]


def test_a_fifo_or_folder_in_the_cache_is_reported_not_read(tmp_path, capsys):
    fifo = tmp_path / "tasks" / "k.json"
    fifo.parent.mkdir()
    os.mkfifo(fifo)
    assert _returns_within(lambda: load(fifo, "k")) is MISSING
    assert "FIFO" in capsys.readouterr().err
    (tmp_path / "d.json").mkdir()
    assert load(tmp_path / "d.json", "k") is MISSING
    assert "folder" in capsys.readouterr().err


# ---------------------------------------------------------------- tracebacks


@pytest.mark.parametrize("value", ["9" * 400, "[" + "9" * 400 + ", 0, 0, 0]", "9" * 5000])
def test_huge_integers_are_one_line(capsys, value):
    refused(capsys, ["solve", "exp1", "--set", f"weights.sigma_dynamics={value}"], "--set")


def test_huge_integers_in_a_file(capsys, tmp_path, exp1_file):
    for text in ("9" * 400, "9" * 5000):
        bad = tmp_path / "bad.toml"
        bad.write_text(exp1_file.read_text() + f"\n[comms]\nradius = {text}\n")
        refused(capsys, ["solve", str(bad)], "bad.toml")
    doc = {"name": "x", "mode": "tracking", "time": {"dt": 0.1, "horizon": 5}, "weights": {"Q": [10 ** 400, 1, 1, 1]},
           "robots": [{"start": [0, 0, 0, 0], "reference": {"type": "state", "value": [0, 0, 0, 0]}}]}
    with pytest.raises(ValueError, match="weights.Q"):
        parse_spec(doc)


@pytest.mark.parametrize("flag", ["--set", "--grid"])
def test_deep_brackets_are_one_line(capsys, tmp_path, flag):
    argv = ["solve", "exp1"] if flag == "--set" else ["sweep", "exp1", "--out", str(tmp_path / "sw")]
    refused(capsys, [*argv, flag, "time.horizon=" + "[" * 3000], "nested too deep")


def test_interrupt_inside_a_compiled_kernel_is_exit_130(monkeypatch, capsys):
    def kernel(args):
        try:
            raise KeyboardInterrupt
        except KeyboardInterrupt as e:  # what numba's dispatcher raises when SIGINT lands inside it
            raise SystemError("CPUDispatcher(chain_pass) returned a result with an exception set") from e

    monkeypatch.setattr(cli, "_cmd_solve", kernel)
    assert cli.main(["solve", "exp1"]) == 130
    err = capsys.readouterr().err
    assert err.startswith("interrupted") and "SystemError" not in err and err.count("\n") == 1


calls = []


def _interrupted_task(i):
    calls.append(i)
    try:
        raise KeyboardInterrupt
    except KeyboardInterrupt as e:
        raise SystemError("CPUDispatcher(chain_pass)") from e


def test_an_interrupted_task_is_not_retried():
    calls.clear()
    with pytest.raises(KeyboardInterrupt):
        run_tasks(_interrupted_task, [(0,), (1,)], jobs=1, retries=3, progress=False)
    assert calls == [0]
    assert not interrupted(SystemError("a real one"))


def test_ascii_stdout_gets_escapes(tmp_path):
    p = subprocess.run([BIN, "study", "--help"], capture_output=True, text=True,
                       env={**os.environ, "PYTHONIOENCODING": "ascii"})
    assert p.returncode == 0, p.stderr
    assert "mean \\xb1 std" in p.stdout


def test_no_raw_escape_from_init(tmp_path, capsys):
    assert cli.main(["init", str(tmp_path / "a\x1b[2Jb.toml")]) == 0
    out = capsys.readouterr().out
    assert "\x1b" not in out and "\\x1b" in out


# ---------------------------------------------------------------- messages


def test_index_into_a_table_says_so(capsys):
    err = refused(capsys, ["solve", "exp1", "--set", "time[0]=1"], "time is not an array of tables")
    assert "has 0" not in err
    refused(capsys, ["solve", "exp1", "--set", "robots[7].start=[0,0,0,0]"], "robots has 2 (indices 0 to 1)")


def test_a_bom_file_reads_as_the_same_spec(tmp_path, exp1_file):
    bom = tmp_path / "bom.toml"
    bom.write_bytes(b"\xef\xbb\xbf" + exp1_file.read_bytes())
    assert load_spec(bom).fingerprint() == load_spec(exp1_file).fingerprint()


def test_solve_a_folder_names_it(capsys, tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    err = refused(capsys, ["solve", "./"], "is a folder")
    assert f"error: {tmp_path.resolve()}: is a folder" in err


def test_a_bad_set_key_is_blamed_on_set_and_a_grid_key_on_grid(capsys, tmp_path):
    refused(capsys, ["solve", "exp1", "--set", "time.horizn=3"], "error: --set time.horizn=3: time.horizn: unknown key")
    refused(capsys, ["sweep", "exp1", "--grid", "time.horizn=3,4", "--out", str(tmp_path / "sw")],
            "error: --grid time.horizn=3: time.horizn")
    # a file's own error stays the file's
    refused(capsys, ["solve", "exp1", "--set", "time.horizon=0"], "--set time.horizon=0: time.horizon")


def test_exploding_dynamics_are_refused_before_the_solve(capsys):
    err = refused(capsys, ["solve", "exp1", "--set", "model.type=linear", "--set", "model.B=[[0,0],[0,0],[1,0],[0,1]]",
                           "--set", "model.A=[[1e200,0,0,0],[0,1,0,0],[0,0,1,0],[0,0,0,1]]"], "model.A")
    assert "RuntimeWarning" not in err and "iteration -1" not in err


def test_growth_is_the_eigenvalues_power():
    spec = load_spec("exp1")
    assert check_growth(spec, 1_000_000) == 0.0  # a double integrator: rho(I + dt A) = 1
    a, dt, N = 3.0, spec.dt, 200
    lin = load_spec("exp1", ("model.type=linear", "model.B=[[0,0],[0,0],[1,0],[0,1]]",
                             f"model.A=[[{a},0,0,0],[0,0,0,0],[0,0,0,0],[0,0,0,0]]"))
    assert check_growth(lin, N) == pytest.approx(N * np.log10(1 + dt * a), rel=1e-12)


# ---------------------------------------------------------------- overrides echoed and recorded


@pytest.mark.slow
def test_solve_echoes_set(capsys):
    assert cli.main(["solve", "exp1", "--set", "time.horizon=20", "--no-covariances"]) == 0
    assert "  --set           time.horizon=20" in capsys.readouterr().out


# ---------------------------------------------------------------- real signals


def _group(pid):
    return subprocess.run(["pgrep", "-g", str(pid)], capture_output=True, text=True).stdout.split()


def _start(args, tmp_path):
    return subprocess.Popen([BIN, *args], stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True,
                            start_new_session=True, cwd=tmp_path)


def _gone(pid, seconds=15.0):
    end = time.time() + seconds
    while _group(pid) and time.time() < end:
        time.sleep(0.3)
    return _group(pid)


@pytest.mark.slow
@pytest.mark.parametrize("jobs", ["1", "2"])
def test_ctrl_c_during_a_sweep_stops_cleanly(tmp_path, jobs):
    out = tmp_path / "sw"
    grid = "time.horizon=" + ",".join(str(15000 + i) for i in range(8))
    p = _start(["sweep", "exp1", "--grid", grid, "--jobs", jobs, "--out", str(out)], tmp_path)
    end = time.time() + 120
    while not list((out / "tasks").glob("*.json")) and time.time() < end and p.poll() is None:
        time.sleep(0.2)  # compiled and solving: the first result is in, at least six tasks are left
    os.killpg(p.pid, signal.SIGINT)
    _, err = p.communicate(timeout=60)
    assert p.returncode == 130, err
    assert "Traceback" not in err and "SystemError" not in err and "failed" not in err
    assert not _gone(p.pid), "a worker outlived the interrupt"
    entries = sorted((out / "tasks").glob("*.json")) if (out / "tasks").exists() else []
    time.sleep(3)
    after = sorted((out / "tasks").glob("*.json")) if (out / "tasks").exists() else []
    assert after == entries, "a result was written after the interrupt"
    assert not (out / "sweep.csv").exists()


@pytest.mark.slow
def test_sigkill_of_a_pool_sweep_leaves_no_worker(tmp_path):
    grid = "time.horizon=" + ",".join(str(15000 + i) for i in range(8))  # ~30 s of work: killed mid-sweep
    p = _start(["sweep", "exp1", "--grid", grid, "--jobs", "2", "--out", str(tmp_path / "sw")], tmp_path)
    end = time.time() + 60
    while len(_group(p.pid)) < 3 and time.time() < end and p.poll() is None:
        time.sleep(0.2)
    time.sleep(1)  # the workers are solving
    assert p.poll() is None and len(_group(p.pid)) >= 3  # the sweep, its workers and the resource tracker
    os.kill(p.pid, signal.SIGKILL)
    p.wait()
    assert not _gone(p.pid), "workers outlived their parent"


def test_a_plot_fifo_is_refused_before_the_solve(capsys, tmp_path):
    fifo = tmp_path / "p.png"
    os.mkfifo(fifo)
    refused(capsys, ["solve", "exp1", "--plot", str(fifo)], "is a FIFO")


def test_every_spec_error_in_one_run(capsys, tmp_path, exp1_file):
    text = exp1_file.read_text().replace("horizon = ", "horizn = ", 1).replace("R = [", "Rr = [", 1)
    bad = tmp_path / "typo.toml"
    bad.write_text(text + "\n[noise]\nmeasurement_std = -1.0\n" if "[noise]" not in text else
                   text.replace("[noise]", "[noise]\nmeasurement_std = -1.0", 1))
    err = refused(capsys, ["solve", str(bad)], "typo.toml: time.horizn: unknown key", "weights.Rr: unknown key",
                  "noise.measurement_std")
    assert err.count("typo.toml") == 1  # the file named once, each key after it
    # a --set of its own is blamed on itself beside the file's
    refused(capsys, ["solve", "exp1", "--set", "time.horizn=3", "--set", "weights.Q=3"],
                  "--set time.horizn=3: time.horizn", "--set weights.Q=3: weights.Q")
