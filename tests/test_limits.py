"""Size limits before any work: the estimate against the compiler and a measured peak; refusals in < 5 s."""

import dataclasses
import time
import tracemalloc

import numpy as np
import pytest
import tomli_w

import unigbp_bench as ub
from unigbp_bench import cli, limits
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import solve_gbp
from unigbp_bench.spec import shipped_specs


def _doc(mode="tracking", robots=1, horizon=10, n=4):
    doc = {"mode": mode, "time": {"dt": 0.1, "horizon": horizon},
           "weights": {"Q": [1.0] * n, "R": [1.0, 1.0]}, "robots": []}
    if n != 4:
        A, B = np.zeros((n, n), dtype=int), np.zeros((n, 2), dtype=int)
        A[0, 2], B[2, 0], B[3, 1] = 1, 1, 1
        doc["model"] = {"type": "linear", "A": A.tolist(), "B": B.tolist()}
    for i in range(robots):
        r = {"start": [2.0 * i] + [0.0] * (n - 1)}
        if mode == "tracking" or n != 4:
            r["reference"] = {"type": "state", "value": [2.0 * i] + [0.0] * (n - 1)}
        else:
            r["goal"] = [2.0 * i, 5.0]
        doc["robots"].append(r)
    return doc


def _refused_fast(argv, capsys, words):
    import unigbp_bench.studies.experiments  # noqa: F401 - imports are not the work being timed

    t0 = time.perf_counter()
    assert cli.main(argv) == 2
    assert time.perf_counter() - t0 < 5, "refused before any work"
    err = capsys.readouterr().err
    assert err.startswith("error: ") and err.count("\n") == 1 and words in err, err
    return err


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp3"])
def test_counts_match_the_compiler_for_the_shipped_specs(name):
    spec = ub.load_spec(name)
    g = ub.compile_spec(spec)
    est = limits.estimate(spec)
    assert (est.variables, est.factors) == (g.n_variables, g.n_factors)
    D = [sum(b.template.dims) for b in g.batches for _ in range(len(b))]
    assert est.floats == sum(d * d + d for d in D)


def test_counts_match_the_compiler_for_random_specs():
    rng = np.random.default_rng(3)
    for mode in ("tracking", "planning"):
        for robots in (1, 3):
            spec = random_spec(rng, robots=robots, mode=mode, horizon=7)
            g = ub.compile_spec(spec)
            assert (limits.estimate(spec).variables, limits.estimate(spec).factors) == (g.n_variables, g.n_factors)


@pytest.mark.parametrize("doc", [_doc("tracking", 1, 1000), _doc("planning", 3, 100), _doc("tracking", 1, 40, n=30)],
                         ids=["long-chain", "collisions", "wide-state"])
def test_estimate_bounds_the_measured_peak(doc):
    """Measured with tracemalloc (every NumPy buffer): the estimate is above the peak, within 3x."""
    spec = ub.parse_spec(doc, "m.toml")
    solve_gbp(ub.compile_spec(spec), max_iters=3)  # compiles the kernels first: their compile is not the solve's memory
    tracemalloc.start()
    try:
        solve_gbp(ub.compile_spec(spec), max_iters=3)
        peak = tracemalloc.get_traced_memory()[1]
    finally:
        tracemalloc.stop()
    ratio = limits.estimate(spec, "gbp").bytes / peak
    assert 1.0 <= ratio <= 3.0, ratio


def test_budget_refusal_names_the_size(capsys):
    est = limits.estimate(ub.load_spec("exp1"))
    err = _refused_fast(["solve", "exp1", "--max-memory", "0.001"], capsys, "needs about")
    assert f"needs about {est.gib:.3g} GiB" in err and "0.001 GiB budget" in err


def test_a_million_steps_is_refused_up_front(tmp_path, capsys):
    f = tmp_path / "long.toml"
    f.write_text(tomli_w.dumps(_doc("planning", 2, 1_000_000)))
    err = _refused_fast(["solve", str(f), "--max-memory", "16"], capsys, "needs about")
    assert "6000004 variables" in err  # x and r: 2 x 1000001 each, u: 2 x 1000000


@pytest.mark.slow
def test_ten_thousand_robots_are_refused_up_front(tmp_path, capsys):
    f = tmp_path / "crowd.toml"
    f.write_text(tomli_w.dumps(_doc("planning", 10_000, 20)))
    _refused_fast(["solve", str(f)], capsys, "needs about")


def test_a_wide_state_model_is_refused_up_front(tmp_path, capsys):
    f = tmp_path / "wide.toml"
    f.write_text(tomli_w.dumps(_doc("tracking", 1, 2000, n=200)))
    _refused_fast(["solve", str(f), "--max-memory", "16"], capsys, "needs about")
    huge = tmp_path / "huge.toml"  # the 2000-state model does not even fit the file-size cap
    huge.write_text("A = [" + ", ".join(["[" + ", ".join(["0"] * 2000) + "]"] * 2000) + "]\n")
    _refused_fast(["solve", str(huge)], capsys, "larger than 1024 KiB")


def test_gtsam_marginals_of_a_long_chain_are_refused(tmp_path, capsys, monkeypatch):
    """horizon 1e5 with --solver gtsam crashed inside gtsam.Marginals (SIGSEGV, exit 139) on an 8 MiB stack."""
    monkeypatch.setattr(limits.resource, "getrlimit", lambda which: (8 * 1024 ** 2, limits.resource.RLIM_INFINITY))
    f = tmp_path / "chain.toml"
    f.write_text(tomli_w.dumps(_doc("tracking", 1, 100_000)))
    _refused_fast(["solve", str(f), "--solver", "gtsam"], capsys, "gtsam.Marginals")
    spec = ub.load_spec(f)
    assert limits.check_solve(spec, "gtsam", covariances=False).variables == 200_001  # allowed without them
    assert limits.check_solve(spec, "gbp").variables == 200_001
    monkeypatch.setattr(limits.resource, "getrlimit", lambda which: (64 * 1024 ** 2, limits.resource.RLIM_INFINITY))
    assert limits.gtsam_marginal_limit() == 8 * limits.GTSAM_MARGINAL_VARIABLES_PER_8MIB


@pytest.mark.parametrize("argv", [["verify", "--seeds", "1000000000"], ["study", "exp1", "--seeds", "1001"]])
def test_seeds_are_capped(argv, tmp_path, capsys):
    _refused_fast([*argv, "--out", str(tmp_path / "o")], capsys, f"between 1 and {limits.MAX_SEEDS}")
    assert not (tmp_path / "o").exists()


@pytest.mark.parametrize("duration,words", [("1e300", "at most 36000"), ("1e7", "at most 36000"),
                                            ("0.04", "less than one control step"), ("inf", "finite")])
def test_study_duration_is_checked_before_work(duration, words, tmp_path, capsys):
    _refused_fast(["study", "exp1", "--duration", duration, "--out", str(tmp_path / "o")], capsys, words)
    assert not (tmp_path / "o").exists()


def test_check_duration_counts_steps_like_the_closed_loop():
    from unigbp_bench.control import n_steps

    spec = ub.load_spec(shipped_specs()["exp1"])
    for d in (0.1, 0.25, 3.0, 3600.0):
        assert limits.check_duration(spec, d) == n_steps(dataclasses.replace(spec, duration=d))


def test_the_cli_knows_every_study_and_its_spec():
    """`study` checks --duration on the shipped spec of the study's name before loading the closed-loop code."""
    from unigbp_bench.studies.experiments import STUDIES

    assert cli.study_names() == ("exp1", "exp2", "exp3") == tuple(STUDIES)
    assert all(cfg["spec"] == name for name, cfg in STUDIES.items())
    assert set(cli.study_names()) <= set(shipped_specs())


def test_the_parser_loads_no_study_code():
    """``--help`` stays fast: building the parser imports neither the studies nor the solvers."""
    import subprocess
    import sys
    import tempfile

    code = ("import sys; from unigbp_bench import cli; cli.build_parser(); "
            "print(sorted(m for m in sys.modules if m.startswith(('unigbp_bench.studies', 'unigbp_bench.solvers'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=tempfile.gettempdir()).stdout  # the installed package, not the source
    assert out.strip() == "[]"


def test_running_out_of_memory_anyway_is_one_line_and_exit_1(monkeypatch, capsys):
    from unigbp_bench import api

    def no_memory(*args, **kwargs):
        raise MemoryError

    monkeypatch.setattr(api, "solve", no_memory)
    assert cli.main(["solve", "exp1"]) == 1
    err = capsys.readouterr().err
    assert err.startswith("error: out of memory") and err.count("\n") == 1
