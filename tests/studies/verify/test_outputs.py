"""The table rows: each claim's verdict and figure, with what that figure is."""

from unigbp_bench.studies.verify import Claim, claim_rows


def test_claim_rows_give_each_figure_with_what_it_is():
    claims = [Claim("a", "", "must-hold", 3e-15, 1e-8, 2),
              Claim("b", "", "must-fail", 0.28, 1e-8, 2),
              Claim("c", "", "report", 0.17, None, 3, value=0.09, unit="variance ratio", deviation_label="max |dS|"),
              Claim("d", "", "report", 0.22, None, 5, value=0.22, unit="log-log slope")]
    rows = {r["id"]: r for r in claim_rows(claims)}
    assert (rows["a"]["verdict"], rows["a"]["figure"], rows["a"]["what the figure is"]) == \
        ("holds", 3e-15, "max abs deviation")
    assert rows["b"]["verdict"] == "fails, as stated" and rows["b"]["figure"] == 0.28
    assert (rows["c"]["figure"], rows["c"]["what the figure is"]) == (0.09, "variance ratio; max |dS|: 0.17")
    assert (rows["d"]["verdict"], rows["d"]["figure"], rows["d"]["what the figure is"]) == \
        ("reported", 0.22, "log-log slope")
    assert claim_rows([Claim("e", "", "must-hold", 1.0, 1e-8, 1)])[0]["verdict"] == "FAILS"
