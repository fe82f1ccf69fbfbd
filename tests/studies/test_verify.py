"""The theorem study: the verify.json contract, and every claim ok on a fresh install."""

import json

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench.spec import load_spec
from unigbp_bench.studies import verify
from unigbp_bench.studies.verify import Claim, paper_eq25_graph

REQUIRED = {"T0-means": "must-hold", "T0-covariances-tree": "must-hold", "T0-covariances-loopy": "report",
            "T1-rts": "must-hold", "T1-filterpy-naive": "must-fail", "T2-lqr-soft": "must-hold",
            "T2-lqr-hard": "must-hold", "T2-dlqr-limit": "report", "T3-corrected": "must-hold",
            "T3-paper-literal": "must-fail", "T4-joint-gap": "report", "T1-closed-loop": "must-hold",
            "T1-closed-loop-belief-carry": "must-fail", "T4-closed-loop": "report"}


def test_claim_kinds_decide_ok():
    assert Claim("a", "", "must-hold", 1e-9, 1e-8, 1).ok
    assert not Claim("a", "", "must-hold", 1e-7, 1e-8, 1).ok
    assert Claim("a", "", "must-fail", 0.4, 1e-8, 1).ok
    assert not Claim("a", "", "must-fail", 1e-12, 1e-8, 1).ok
    assert Claim("a", "", "report", 0.3, None, 1).ok and not Claim("a", "", "report", np.nan, None, 1).ok


@pytest.fixture(scope="module")
def verify_run(tmp_path_factory):
    out = tmp_path_factory.mktemp("verify")
    rc = cli.main(["verify", "--out", str(out), "--seeds", "1"])
    return rc, out


def test_claim_rows_give_each_figure_with_what_it_is():
    claims = [verify.Claim("a", "", "must-hold", 3e-15, 1e-8, 2),
              verify.Claim("b", "", "must-fail", 0.28, 1e-8, 2),
              verify.Claim("c", "", "report", 0.17, None, 3, value=0.09, unit="variance ratio",
                           deviation_label="max |dS|"),
              verify.Claim("d", "", "report", 0.22, None, 5, value=0.22, unit="log-log slope")]
    rows = {r["id"]: r for r in verify.claim_rows(claims)}
    assert (rows["a"]["verdict"], rows["a"]["figure"], rows["a"]["what the figure is"]) == \
        ("holds", 3e-15, "max abs deviation")
    assert rows["b"]["verdict"] == "fails, as stated" and rows["b"]["figure"] == 0.28
    assert (rows["c"]["figure"], rows["c"]["what the figure is"]) == (0.09, "variance ratio; max |dS|: 0.17")
    assert (rows["d"]["verdict"], rows["d"]["figure"], rows["d"]["what the figure is"]) == \
        ("reported", 0.22, "log-log slope")
    assert verify.claim_rows([verify.Claim("e", "", "must-hold", 1.0, 1e-8, 1)])[0]["verdict"] == "FAILS"


def test_verify_exits_0_and_writes_the_contract(verify_run):
    rc, out = verify_run
    assert rc == 0
    doc = json.loads((out / "verify.json").read_text())
    claims = {c["id"]: c for c in doc["claims"]}
    assert set(REQUIRED) <= set(claims)
    for cid, kind in REQUIRED.items():
        c = claims[cid]
        assert set(c) == {"id", "statement", "kind", "ok", "max_abs_deviation", "tolerance", "value", "unit",
                          "deviation_label", "cases", "detail"}
        # a report row's headline figure has its own column; a deviation label only on report rows
        assert (c["value"] is not None and bool(c["unit"])) == (kind == "report")
        assert not c["deviation_label"] or kind == "report"
        assert c["kind"] == kind and c["ok"] is True and c["cases"] >= 1
        if kind != "report":
            assert c["tolerance"] == 1e-8
    # every must-hold claim past T0 names both solvers
    for cid in ("T1-rts", "T2-lqr-soft", "T3-corrected"):
        assert {"gbp", "gtsam"} <= set(claims[cid]["detail"])
    # T1 also holds with a position-only sensor (C = [I_2 0]) on every tracking case
    t1 = claims["T1-rts"]["detail"]["gbp"]
    assert {k.replace("/position-sensor", "") for k in t1 if "/position-sensor/" in k} == \
        {k for k in t1 if "/position-sensor/" not in k}
    # the paper's literal statement fails by order 0.1-1 on its own geometry (docs/model.md#t3)
    assert claims["T3-paper-literal"]["detail"]["paper_geometry_gap"] > 0.1
    series = claims["T2-dlqr-limit"]["detail"]["max_abs_gain_difference_by_N"]
    assert claims["T2-dlqr-limit"]["max_abs_deviation"] == max(series.values()) > 1.0  # N = 5
    assert claims["T2-dlqr-limit"]["value"] == series[max(series, key=int)] < 1e-8
    loopy = claims["T0-covariances-loopy"]
    assert loopy["value"] == min(v["min_variance_ratio_gbp_over_true"] for v in loopy["detail"]["per_spec"].values())
    # T4: the gap shrinks as the measurement precision grows
    gaps = claims["T4-joint-gap"]["detail"]["gap_by_measurement_precision"]["gtsam"]
    ordered = [gaps[k] for k in sorted(gaps, key=float)]
    assert ordered[0] > 10 * ordered[-1]
    # T1 in closed loop: every sensor variant, the distributed controller too; the ablation fails by far
    t1c = claims["T1-closed-loop"]["detail"]["max_abs_deviation_per_case"]
    assert {"exp1/position", "exp2/position/period-3", "exp3/full-state/distributed"} <= set(t1c)
    assert claims["T1-closed-loop-belief-carry"]["max_abs_deviation"] > 1e-2
    # T4 in closed loop: with a position-only sensor GBP tracks and estimates velocity like KF + LQR
    # (within 1.2x); the ablation that double counts the control costs does not
    t4c = claims["T4-closed-loop"]["detail"]["per_sensor"]["position"]
    assert t4c["gbp"]["tracking_rmse_over_kf_lqr"] < 1.2 and t4c["gbp"]["velocity_estimate_rmse_over_kf"] < 1.2
    assert t4c["gbp carry=belief (ablation)"]["velocity_estimate_rmse_over_kf"] > 5
    text = (out / "verify.md").read_text()
    assert "verify_gbp_error.png" in text and (out / "verify_gbp_error.png").stat().st_size > 0
    for cid in REQUIRED:
        assert f"`{cid}`" in text


def test_t5_distributed_rows(verify_run):
    """T5 (distributed GBP): the two must-hold rows at their tolerances, the two reports measured."""
    _, out = verify_run
    claims = {c["id"]: c for c in json.loads((out / "verify.json").read_text())["claims"]}
    eq = claims["T5-distributed-equals-central"]
    assert eq["ok"] and eq["tolerance"] == 1e-9 and eq["max_abs_deviation"] <= 1e-9
    assert {"exp2/gtsam", "exp3/gtsam", "exp3/central"} <= set(eq["detail"]["max_abs_deviation_per_case"])
    local = claims["T5-local-communication"]
    assert local["ok"] and local["max_abs_deviation"] == 0
    assert all(c["messages_within_radius"] > 0 for c in local["detail"]["per_case"].values())
    bounded = claims["T5-bounded-communication"]["detail"]
    per = bounded["per_team_size"]
    assert set(per) == {str(r) for r in (2, 4, 8, 16, 32, 64, 128)}
    assert per["128"]["bytes_per_robot_step"] == per["16"]["bytes_per_robot_step"]  # flat at fixed density
    drop = claims["T5-dropout"]["detail"]["per_gamma"]
    assert drop["0"]["window_error_vs_gtsam"] < 1e-6 < drop["0.7"]["window_error_vs_gtsam"]
    assert drop["0.7"]["min_distance"] < drop["0"]["min_distance"]
    text = (out / "verify.md").read_text()
    assert "**T5, distributed GBP.**" in text


def test_eq25_graph_halves_the_tracking_weight():
    """By hand: with a single step the eq. 25 graph marginalises to weight Q/2 on x - ref (dense check)."""
    spec = load_spec("exp1")
    g = paper_eq25_graph(spec)
    assert g.n_factors == sum(len(b) for b in g.batches)
    kinds = {b.name for b in g.batches}
    assert kinds == {"start", "dynamics", "effort", "plan_tracking", "reference_prior"}
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    # the Schur complement onto x_1 of robot 0 from its r_1 block: Q - Q (2Q)^-1 Q = Q / 2
    o = g.offsets
    x1, r1 = g.id(0, "x", 1), g.id(0, "r", 1)
    Hrr = H[o[r1]:o[r1 + 1], o[r1]:o[r1 + 1]]
    Hxr = H[o[x1]:o[x1 + 1], o[r1]:o[r1 + 1]]
    Q = spec.weights.Q
    np.testing.assert_allclose(Q - Hxr @ np.linalg.solve(Hrr, Hxr.T), Q / 2, atol=1e-12)
