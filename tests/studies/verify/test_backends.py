"""T0 in the verify run: the loopy covariance row reports the worst variance ratio over its specs."""

import pytest


@pytest.mark.slow
def test_t0_loopy_row_reports_the_worst_variance_ratio(verify_claims):
    loopy = verify_claims["T0-covariances-loopy"]
    assert loopy["value"] == min(v["min_variance_ratio_gbp_over_true"] for v in loopy["detail"]["per_spec"].values())
