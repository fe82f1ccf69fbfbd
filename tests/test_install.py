"""Packaging: one namespace, shipped specs found by name from any folder, the README's commands."""

import importlib.util
import os
import re
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest

import unigbp_bench

ROOT = Path(__file__).resolve().parents[1]


def test_one_namespace_and_no_top_level_solvers_or_baselines():
    for sub in ("solvers", "baselines", "studies"):
        assert importlib.util.find_spec(f"unigbp_bench.{sub}") is not None
    for name in ("solvers", "baselines", "studies"):
        spec = importlib.util.find_spec(name)
        assert spec is None or "unigbp_bench" not in str(spec.origin or ""), name


@pytest.mark.skipif(not os.environ.get("CI"), reason="CI installs non-editable; developers may not")
def test_ci_runs_against_a_non_editable_install():
    pkg = Path(unigbp_bench.__file__).resolve()
    assert "site-packages" in pkg.parts, pkg
    from unigbp_bench.studies import SPEC_DIR

    assert (SPEC_DIR / "exp1.toml").is_file() and "site-packages" in SPEC_DIR.parts


@pytest.mark.slow
def test_solve_a_shipped_spec_by_name_from_another_folder(tmp_path):
    exe = Path(sys.executable).with_name("unigbp-bench")
    cmd = [str(exe)] if exe.exists() else [sys.executable, "-m", "unigbp_bench.cli"]
    p = subprocess.run([*cmd, "solve", "exp1", "--out", "exp1.npz"], cwd=tmp_path, capture_output=True,
                       text=True, timeout=300)
    assert p.returncode == 0, p.stderr
    assert np.load(tmp_path / "exp1.npz")["x"].shape == (2, 201, 4)


def test_readme_states_the_two_commands_and_ci_runs_the_test_one():
    readme = (ROOT / "README.md").read_text()
    block = re.search(r"## Set-up: two commands.*?```bash\n(.*?)```", readme, re.S).group(1)
    commands = [line.split("#")[0].strip() for line in block.strip().splitlines()]
    assert commands == ["pip install . && unigbp-bench report --out results",
                        'pip install ".[test]" && pytest -m "slow or not slow"']
    ci = (ROOT / ".ci" / "run").read_text()
    assert 'pip install --quiet ".[test]"' in ci and '\npytest -m "slow or not slow"\n' in ci


@pytest.mark.slow
def test_main_job_writes_the_report(tmp_path):
    from unigbp_bench import cli

    assert cli.main(["report", "--out", str(tmp_path)]) == 0
    text = (tmp_path / "REPORT.md").read_text()
    for name in ("exp1", "exp2", "exp3"):
        assert f"{name}_trajectories.png" in text and (tmp_path / f"{name}_trajectories.png").stat().st_size
    import csv

    rows = list(csv.DictReader((tmp_path / "solve.csv").open()))
    assert len(rows) == 3
    for r in rows:
        assert float(r["max_dev_x"]) < 1e-5 and r["gbp_converged"] == "True"
    assert "verify.md" in text and (tmp_path / "verify.json").is_file()
    # a second run finds every result in place and redoes nothing: the same tables, in seconds
    import time

    t0 = time.perf_counter()
    assert cli.main(["report", "--out", str(tmp_path)]) == 0
    assert time.perf_counter() - t0 < 15
    assert list(csv.DictReader((tmp_path / "solve.csv").open())) == rows


def test_provenance_names_the_commit_of_the_checkout_it_was_built_from():
    """Editable or not (CI installs a wheel built from its clone), the tables name the commit."""
    from unigbp_bench import tables

    head = subprocess.run(["git", "-C", str(ROOT), "rev-parse", "--short=12", "HEAD"], capture_output=True, text=True)
    if head.returncode != 0:
        pytest.skip("the tests do not run from a git checkout")
    assert tables.provenance()["git commit"].startswith(head.stdout.strip())
