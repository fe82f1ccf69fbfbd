"""T5 (distributed GBP) in the verify run: the two must-hold rows at their tolerances, the two reports
measured."""

import pytest


@pytest.mark.slow
def test_t5_distributed_rows(verify_claims):
    eq = verify_claims["T5-distributed-equals-central"]
    assert eq["ok"] and eq["tolerance"] == 1e-9 and eq["max_abs_deviation"] <= 1e-9
    assert {"exp2/gtsam", "exp3/gtsam", "exp3/central"} <= set(eq["detail"]["max_abs_deviation_per_case"])
    local = verify_claims["T5-local-communication"]
    assert local["ok"] and local["max_abs_deviation"] == 0
    assert all(c["messages_within_radius"] > 0 for c in local["detail"]["per_case"].values())
    bounded = verify_claims["T5-bounded-communication"]["detail"]
    per = bounded["per_team_size"]
    assert set(per) == {str(r) for r in (2, 4, 8, 16, 32, 64, 128)}
    assert per["128"]["bytes_per_robot_step"] == per["16"]["bytes_per_robot_step"]  # flat at fixed density
    drop = verify_claims["T5-dropout"]["detail"]["per_gamma"]
    assert drop["0"]["window_error_vs_gtsam"] < 1e-6 < drop["0.7"]["window_error_vs_gtsam"]
    assert drop["0.7"]["min_distance"] < drop["0"]["min_distance"]
