"""The layers import downwards only: the spec and the graph IR load without the studies or the solvers."""

import subprocess
import sys
import tempfile

import pytest


@pytest.mark.parametrize("module", ["unigbp_bench.spec", "unigbp_bench.graph", "unigbp_bench.settings",
                                    "unigbp_bench.api", "unigbp_bench.cli", "unigbp_bench.cli_parser", "unigbp_bench"])
def test_a_core_module_imports_no_study_and_no_solver(module):
    code = (f"import sys, {module}; print(sorted(m for m in sys.modules "
            "if m.startswith(('unigbp_bench.studies', 'unigbp_bench.solvers', 'unigbp_bench.control'))))")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=tempfile.gettempdir()).stdout  # the installed package, not the source
    assert out.strip() == "[]", f"{module} pulls in {out.strip()}"


def test_the_shipped_specs_are_found_without_importing_the_studies():
    code = ("import sys; from unigbp_bench.spec import load_spec, shipped_specs; s = load_spec('exp1'); "
            "print(sorted(shipped_specs()), s.name, 'unigbp_bench.studies' in sys.modules)")
    out = subprocess.run([sys.executable, "-c", code], capture_output=True, text=True, check=True,
                         cwd=tempfile.gettempdir()).stdout.split()  # the installed package, not the source
    assert out[:3] == ["['exp1',", "'exp2',", "'exp3']"] and out[-1] == "False"
