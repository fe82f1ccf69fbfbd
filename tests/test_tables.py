"""Tables for papers: readable headers, no rounding across a threshold, booktabs LaTeX, provenance."""

import re

import numpy as np
from hypothesis import given
from hypothesis import strategies as st

from unigbp_bench import tables


def test_a_number_is_never_rounded_onto_or_across_its_threshold():
    assert tables.fmt(1.3198, 4) == "1.32"  # the bug: next to r* = 1.32 this reads "inside r*"
    assert tables.fmt(1.3198, 4, [1.32]) == "1.3198"
    assert tables.fmt(1.32, 4, [1.32]) == "1.32"
    assert tables.fmt(1.32004, 4, [1.32, 1.2]) == "1.32"  + "004"
    assert tables.fmt(2.5, 4, [1.32]) == "2.5"
    assert tables.fmt(float("nan")) == "n/a" and tables.fmt(True) == "yes" and tables.fmt(3) == "3"


@given(st.floats(-1e6, 1e6, allow_nan=False), st.floats(-1e6, 1e6, allow_nan=False), st.integers(1, 6))
def test_the_printed_number_sits_on_the_true_side_of_every_threshold(v, t, digits):
    shown = float(tables.fmt(v, digits, [t]))
    assert np.sign(shown - t) == np.sign(v - t)


def test_headers_have_readable_names_and_units():
    md = tables.markdown([{"controller": "gbp", "min_distance": 1.3198, "time_below_r_star": 0.0, "other": 1.0}],
                         thresholds={"min_distance": [1.32]})
    head, _, row = md.splitlines()
    assert head == "| Controller | Min. distance (m) | Time inside r* (s) | other |"
    assert "1.3198" in row
    # a "|" inside a cell is escaped, so that the row keeps its columns
    assert tables.markdown([{"unit": "max |K|"}]).splitlines()[2] == r"| max \|K\| |"
    # CSV keeps the machine-readable keys and every digit
    assert tables.csv_text([{"min_distance": 1.3198123456789}]).splitlines() == ["min_distance", "1.3198123456789"]


def test_latex_is_booktabs_with_escaped_cells_and_a_provenance_comment():
    rows = [{"controller": "dlqr_optuna", "avg_effort": "2.3 ± 0.1", "max_dev_x": 1e-12, "robot": 1},
            {"controller": "a&b %c #d", "avg_effort": "x^2 ~ {y}", "max_dev_x": 3.0, "robot": 2}]
    tex = tables.latex(rows, provenance={"numpy": np.__version__})
    lines = tex.splitlines()
    assert lines[0].startswith("%") and r"\usepackage{booktabs}" in lines[0]
    assert lines[1] == f"% numpy: {np.__version__}"
    body = [ln for ln in lines if not ln.startswith("%")]
    assert body[0] == r"\begin{tabular}{llrr}" and body[-1] == r"\end{tabular}"  # numbers right-aligned
    assert [ln for ln in body if ln in (r"\toprule", r"\midrule", r"\bottomrule")] == [r"\toprule", r"\midrule",
                                                                                       r"\bottomrule"]
    for ln in body[2:-1]:
        if ln.endswith(r"\\"):
            text = re.sub(r"(?<!\\)\$[^$]*\$", "", ln)  # math segments ($^2$, $\pm$) may use ^
            unescaped = re.findall(r"(?<!\\)[&%#_^~]", text)
            assert unescaped.count("&") == 3 and unescaped == ["&"] * 3, ln
            assert ln.count("{") - ln.count(r"\{") == ln.count("}") - ln.count(r"\}")  # groups balanced
            assert ln.count("$") % 2 == 0
    assert r"Avg. effort (m/s$^2$)" in tex and r"2.3 $\pm$ 0.1" in tex and r"dlqr\_optuna" in tex


def test_provenance_names_the_versions():
    import control
    import filterpy
    import scipy

    p = tables.provenance()
    assert p["numpy"] == np.__version__ and p["scipy"] == scipy.__version__
    assert p["control"] == control.__version__ and p["filterpy"] == filterpy.__version__
    assert {"unigbp_bench", "gtsam", "python", "machine", "date"} <= set(p)
    assert re.fullmatch(r"\d{4}-\d\d-\d\d \d\d:\d\d UTC", p["date"])
    assert tables.provenance_markdown(p).count("\n- ") == len(p)
