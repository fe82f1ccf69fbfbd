"""The compiled kernels' cache check and the first-use notice."""

import io
import os
import subprocess
import sys

import pytest

import unigbp_bench as ub
from unigbp_bench.solvers import kernels, solve_gbp


class _Terminal(io.StringIO):
    def isatty(self):
        return True


def test_a_used_kernel_is_cached_and_a_missing_cache_is_seen(monkeypatch):
    solve_gbp(ub.compile_spec(ub.load_spec("exp1"), horizon=5))  # compiles (or loads) the chain kernel
    assert "chain.chain_pass" not in kernels.uncompiled()
    monkeypatch.setattr(kernels.os.path, "exists", lambda path: False)
    missing = kernels.uncompiled()
    assert {"chain.chain_pass", "linalg.factor_messages", "linalg.factor_gradient"} <= set(missing)


def test_the_notice_is_said_once_and_only_to_a_terminal(monkeypatch):
    monkeypatch.setattr(kernels, "uncompiled", lambda: ["chain.chain_pass"])
    monkeypatch.setattr(kernels, "_announced", False)
    log = io.StringIO()
    assert not kernels.announce_compile(log) and log.getvalue() == ""  # not a terminal: silent
    monkeypatch.setattr(kernels, "_announced", False)
    tty = _Terminal()
    assert kernels.announce_compile(tty) and "compiling the GBP engine's kernels" in tty.getvalue()
    assert not kernels.announce_compile(tty) and tty.getvalue().count("compiling") == 1
    monkeypatch.setattr(kernels, "_announced", False)
    monkeypatch.setattr(kernels, "uncompiled", lambda: [])
    assert not kernels.announce_compile(_Terminal())  # everything cached: nothing to say


@pytest.mark.slow
def test_compile_kernels_fills_an_empty_cache_once(tmp_path):
    """In a fresh interpreter with an empty kernel cache (NUMBA_CACHE_DIR): every kernel uncompiled, then
    all compiled by the one warm-up, then nothing left to do."""
    code = ("from unigbp_bench.solvers import kernels; before = kernels.uncompiled(); "
            "seconds = kernels.compile_kernels(); after = kernels.uncompiled(); "
            "print(len(before), seconds > 0, after, kernels.compile_kernels())")
    env = {**os.environ, "NUMBA_CACHE_DIR": str(tmp_path / "numba")}
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, env=env, cwd=tmp_path,
                         timeout=300)
    assert out.returncode == 0, out.stderr
    n_before, did, rest = out.stdout.strip().split(" ", 2)
    assert int(n_before) >= 15 and did == "True"
    assert rest == "[] 0.0"
