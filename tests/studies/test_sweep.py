"""``unigbp-bench sweep`` and the executors: same tables everywhere, restarts redo only what is missing,
failures are retried and reported, never dropped."""

import csv
import importlib
import os
import sys

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench.executor import ExecutorError, run_tasks
from unigbp_bench.spec import SpecError, load_spec
from unigbp_bench.studies import sweep

TINY = ["--set", "time.horizon=5"]
GRID = ["--grid", "weights.sigma_dynamics=1e-3,1e-2"]
FLAKY = '''
def task(i, log):
    with open(log, "a") as f:
        f.write(f"{i}\\n")
    if i == 1:
        raise ValueError(f"task {i} always fails")
    return i * i
'''


def _rows(out):
    return _rows_of(out / "sweep.csv")


def _no_timing(rows):
    return [{k: v for k, v in r.items() if "seconds" not in k} for r in rows]


@pytest.fixture
def flaky(tmp_path, monkeypatch):
    """An importable task that fails for i == 1 and logs every attempt (a module workers can import)."""
    (tmp_path / "sweep_flaky_task.py").write_text(FLAKY)
    monkeypatch.syspath_prepend(str(tmp_path))
    monkeypatch.setenv("PYTHONPATH", os.pathsep.join([str(tmp_path), os.environ.get("PYTHONPATH", "")]))
    mod = importlib.import_module("sweep_flaky_task")
    yield mod, tmp_path / "attempts.log"
    sys.modules.pop("sweep_flaky_task", None)


def _attempts(log):
    return sorted(int(x) for x in log.read_text().split())


def test_split_values_and_grid_parsing():
    assert sweep.split_values("1e-3,[0, 1],'a,b',{x = 1, y = 2}") == ["1e-3", "[0, 1]", "'a,b'", "{x = 1, y = 2}"]
    assert sweep.parse_grid(["time.horizon=5,10", "robots[0].start=[0,0,0,0],[1,0,0,0]"]) == [
        ("time.horizon", ["5", "10"]), ("robots[0].start", ["[0,0,0,0]", "[1,0,0,0]"])]
    for bad in (["time.horizon"], ["time.horizon=5,,6"], ["time.horizon=5", "time.horizon=6"], [],
                ["time.horizon=10,10"], ["time={dt=0.1,horizon=10}", "time.horizon=20,30"],
                ["robots=[]", "robots[0].start=[0,0,0,0]"]):
        with pytest.raises(SpecError):
            sweep.parse_grid(bad)
    assert not sweep.overlap("time.horizon", "time.dt") and not sweep.overlap("robots[1]", "robots[10]")
    assert sweep.overlap("robots", "robots[0].start") and sweep.overlap("weights.Q", "weights")


def test_grid_points_that_give_one_spec_are_refused_before_anything_runs(tmp_path, capsys):
    out = tmp_path / "sw"
    for argv, blamed in ((["--grid", "weights.sigma_dynamics=1e-2,0.01"], "--grid"),  # two spellings, one spec
                         (["--set", "time.horizon=5", "--grid", "time.horizon=6,7"], "--set")):
        assert cli.main(["sweep", "exp1", *argv, "--out", str(out)]) == 2
        err = capsys.readouterr().err
        assert err.count("\n") == 1 and blamed in err, err
        assert not (out / "tasks").exists() and not (out / "sweep.csv").exists()


def test_sweep_table_is_the_direct_solve(tmp_path):
    from unigbp_bench.studies.report import compare

    out = tmp_path / "sw"
    assert cli.main(["sweep", "exp1", *GRID, *TINY, "--seeds", "2", "--jobs", "1", "--out", str(out)]) == 0
    rows = _rows(out)
    assert [r["weights.sigma_dynamics"] for r in rows] == ["1e-3", "1e-2"]
    for r, sigma in zip(rows, (1e-3, 1e-2), strict=True):
        ref, _, _ = compare(load_spec("exp1", ["time.horizon=5", f"weights.sigma_dynamics={sigma}"]))
        assert r["seeds"] == "2" and r["failed"] == "0"
        for k in ("gbp_iterations", "max_dev_x", "max_dev_u", "min_distance_gbp", "factors"):
            assert float(r[k]) == pytest.approx(float(ref[k]), rel=1e-9, abs=1e-15), k
            # the solve is deterministic: the seeds agree (up to the rounding of their mean)
            assert float(r[f"{k}_std"]) <= 4 * np.finfo(float).eps * abs(float(r[k])), k
    md = (out / "sweep.md").read_text()
    assert " ± " in md and "(sweep_weights.sigma_dynamics.png)" in md
    tex = (out / "sweep.tex").read_text()
    assert tex.startswith("%") and "booktabs" in tex.splitlines()[0] and r"\toprule" in tex and r"$\pm$" in tex
    assert (out / "sweep_weights.sigma_dynamics.png").stat().st_size > 1000
    assert len(list((out / "tasks").glob("*.json"))) == 4


@pytest.fixture(scope="module")
def scheduler():
    """The address of a running Dask cluster (two worker processes), as a SLURM job would give."""
    distributed = pytest.importorskip("dask.distributed")
    import logging

    with distributed.LocalCluster(n_workers=2, threads_per_worker=1, dashboard_address=":0",
                                  silence_logs=logging.ERROR) as cluster:
        yield cluster.scheduler_address


@pytest.mark.slow
def test_local_pool_and_dask_cluster_give_identical_tables(tmp_path, scheduler):
    args = ["sweep", "exp1", *GRID, *TINY, "--seeds", "2", "--jobs", "2"]
    assert cli.main([*args, "--out", str(tmp_path / "pool")]) == 0
    assert cli.main([*args, "--executor", "dask", "--scheduler", scheduler, "--out", str(tmp_path / "dask")]) == 0
    pool, dask = _rows(tmp_path / "pool"), _rows(tmp_path / "dask")
    assert len(pool) == 2 and _no_timing(pool) == _no_timing(dask)  # wall times differ run to run
    assert sorted(p.name for p in (tmp_path / "pool" / "tasks").iterdir()) == \
        sorted(p.name for p in (tmp_path / "dask" / "tasks").iterdir()), "the same content-hashed tasks"


@pytest.mark.slow
def test_rerun_finishes_only_the_missing_tasks(tmp_path, monkeypatch):
    calls = []
    real = sweep.solve_metrics
    monkeypatch.setattr(sweep, "solve_metrics", lambda spec, seed: calls.append(seed) or real(spec, seed))
    out = tmp_path / "sw"
    base = ["sweep", "exp1", *TINY, "--seeds", "2", "--jobs", "1", "--out", str(out)]
    assert cli.main([*base, "--grid", "weights.sigma_dynamics=1e-3,1e-2"]) == 0
    assert len(calls) == 4
    first = _rows(out)
    victims = sorted((out / "tasks").glob("*.json"))[:2]  # as if the workers were killed before writing
    for v in victims:
        v.unlink()
    assert cli.main([*base, "--grid", "weights.sigma_dynamics=1e-3,1e-2"]) == 0
    assert len(calls) == 6, "only the two deleted tasks ran again"
    assert _no_timing(_rows(out)) == _no_timing(first)
    assert cli.main([*base, "--grid", "weights.sigma_dynamics=1e-3,1e-2,1e-1"]) == 0
    assert len(calls) == 8, "a wider grid runs only its new point"
    assert cli.main([*base, "--grid", "weights.sigma_dynamics=1e-3,1e-2,1e-1"]) == 0
    assert len(calls) == 8


@pytest.mark.slow
def test_a_task_that_raises_is_retried_then_reported(tmp_path, monkeypatch, capsys):
    attempts = []
    real = sweep.solve_metrics

    def flaky(spec, seed):
        if spec.weights.sigma_dynamics == 1e-2:
            attempts.append(seed)
            raise FloatingPointError("injected failure")
        return real(spec, seed)

    monkeypatch.setattr(sweep, "solve_metrics", flaky)
    out = tmp_path / "sw"
    rc = cli.main(["sweep", "exp1", *GRID, *TINY, "--seeds", "2", "--jobs", "1", "--retries", "2",
                   "--out", str(out)])
    assert rc == 1
    assert sorted(attempts) == [0, 0, 0, 1, 1, 1], "1 + 2 retries per seed"
    rows = {r["weights.sigma_dynamics"]: r for r in _rows(out)}
    assert rows["1e-2"]["failed"] == "2" and rows["1e-2"]["seeds"] == "0"
    assert rows["1e-3"]["failed"] == "0" and rows["1e-3"]["seeds"] == "2"
    md = (out / "sweep.md").read_text()
    assert md.count("FloatingPointError: injected failure (after 3 attempts)") == 2
    assert "failed: weights.sigma_dynamics=1e-2, seed 1: FloatingPointError" in capsys.readouterr().out
    assert len(list((out / "tasks").glob("*.json"))) == 2, "a failure is not cached: a rerun tries again"


def test_process_pool_retries_and_reports(flaky):
    mod, log = flaky
    outcomes = run_tasks(mod.task, [(i, str(log)) for i in range(3)], jobs=2, retries=1, progress=False)
    assert [o.value for o in outcomes] == [0, None, 4]
    assert outcomes[1].error == "ValueError: task 1 always fails" and outcomes[1].attempts == 2
    assert _attempts(log) == [0, 1, 1, 2]


@pytest.mark.slow
def test_dask_retries_and_reports(flaky):
    pytest.importorskip("dask.distributed")
    mod, log = flaky
    outcomes = run_tasks(mod.task, [(i, str(log)) for i in range(3)], executor="dask", jobs=2, retries=2,
                         progress=False)
    assert [o.value for o in outcomes] == [0, None, 4]
    assert outcomes[1].error == "ValueError: task 1 always fails"
    assert _attempts(log) == [0, 1, 1, 1, 2]


def test_dask_missing_is_one_line_naming_the_extra(tmp_path, monkeypatch, capsys):
    monkeypatch.setitem(sys.modules, "dask.distributed", None)  # as if not installed
    rc = cli.main(["sweep", "exp1", *GRID, *TINY, "--executor", "dask", "--out", str(tmp_path / "sw")])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and 'pip install "unigbp_bench[cluster]"' in err
    with pytest.raises(ExecutorError):
        run_tasks(abs, [(1,)], executor="dask", progress=False)


def test_a_bad_grid_value_runs_nothing(tmp_path, capsys):
    out = tmp_path / "sw"
    rc = cli.main(["sweep", "exp1", "--grid", "weights.sigma_dynamics=1e-2,-1", *TINY, "--out", str(out)])
    assert rc == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "weights.sigma_dynamics" in err
    assert not (out / "tasks").exists() and not (out / "sweep.csv").exists()
    assert cli.main(["sweep", "exp1", "--grid", "weights.sigma_dynamicz=1", "--out", str(out)]) == 2
    assert "did you mean 'sigma_dynamics'" in capsys.readouterr().err


@pytest.mark.slow
def test_study_sweep_columns_per_controller(tmp_path):
    from unigbp_bench.control import n_steps, references, run_controller
    from unigbp_bench.studies.experiments import STUDIES
    from unigbp_bench.studies.metrics import metrics

    out = tmp_path / "sw"
    sets = ["--set", "time.duration=0.3", "--set", "time.horizon=10"]
    assert cli.main(["sweep", "exp1", "--what", "study", "--grid", "noise.measurement_std=0.01,0.1", *sets,
                     "--jobs", "1", "--out", str(out)]) == 0
    row = _rows(out)[1]
    assert row["noise.measurement_std"] == "0.1"
    assert "| noise.measurement_std | seeds |" in (out / "sweep.md").read_text(), "a key ending in _std is shown"
    spec = load_spec("exp1", ["time.duration=0.3", "time.horizon=10", "noise.measurement_std=0.1"])
    ref = references(spec, n_steps(spec))
    run = run_controller(spec, "lqr", STUDIES["exp1"]["settings"], 0)
    want = np.mean([r["rmse"] for r in metrics(run, spec, ref)])
    assert float(row["lqr_rmse"]) == pytest.approx(want, rel=1e-12)
    assert {"gbp_rmse", "dlqr_rmse", "gbp_min_distance"} <= set(row)


@pytest.mark.slow
def test_study_seeds_on_the_pool_give_the_same_outputs(tmp_path):
    base = ["study", "exp2", "--duration", "0.2", "--seeds", "2"]
    assert cli.main([*base, "--out", str(tmp_path / "inline")]) == 0
    assert cli.main([*base, "--jobs", "2", "--out", str(tmp_path / "pool")]) == 0
    a, b = (_rows_of(tmp_path / d / "exp2" / "metrics.csv") for d in ("inline", "pool"))
    assert len(a) == 8 and _no_timing(a) == _no_timing(b)  # 4 controllers (modular too) x 2 robots
    za, zb = (np.load(tmp_path / d / "exp2" / "trajectories.npz") for d in ("inline", "pool"))
    assert za.files == zb.files and all(np.array_equal(za[k], zb[k]) for k in za.files)


def _rows_of(path):
    with open(path) as f:
        return list(csv.DictReader(f))
