"""The verify command: exit code 0 and the verify.json contract, every claim ok on a fresh install."""

import json

import pytest

REQUIRED = {"T0-means": "must-hold", "T0-covariances-tree": "must-hold", "T0-covariances-loopy": "report",
            "T1-rts": "must-hold", "T1-filterpy-naive": "must-fail", "T2-lqr-soft": "must-hold",
            "T2-lqr-hard": "must-hold", "T2-dlqr-limit": "report", "T3-corrected": "must-hold",
            "T3-paper-literal": "must-fail", "T4-joint-gap": "report", "T1-closed-loop": "must-hold",
            "T1-closed-loop-belief-carry": "must-fail", "T4-closed-loop": "report"}


@pytest.mark.slow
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


@pytest.mark.slow
def test_the_walkthrough_names_every_claim_and_shows_the_figures(verify_run):
    _, out = verify_run
    text = (out / "verify.md").read_text()
    assert "verify_gbp_error.png" in text and (out / "verify_gbp_error.png").stat().st_size > 0
    for cid in REQUIRED:
        assert f"`{cid}`" in text
    assert "**T5, distributed GBP.**" in text


def test_every_stage_is_submitted_once():
    from unigbp_bench.studies.verify.run import STAGES, SUBMIT_ORDER

    assert sorted(SUBMIT_ORDER) == list(range(len(STAGES))) and STAGES[SUBMIT_ORDER[0]][0] == "T5 distributed"
