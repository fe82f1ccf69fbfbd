"""T4 in the verify run: the joint gap shrinks with the measurement precision; in closed loop GBP with a
position-only sensor tracks and estimates velocity like KF + LQR, the ablation does not."""

import pytest


@pytest.mark.slow
def test_t4_gap_shrinks_as_the_measurement_precision_grows(verify_claims):
    gaps = verify_claims["T4-joint-gap"]["detail"]["gap_by_measurement_precision"]["gtsam"]
    ordered = [gaps[k] for k in sorted(gaps, key=float)]
    assert ordered[0] > 10 * ordered[-1]


@pytest.mark.slow
def test_t4_closed_loop_gbp_is_within_kf_lqr_and_the_ablation_is_not(verify_claims):
    # within 1.2x of KF + LQR; the ablation that double counts the control costs is not
    t4c = verify_claims["T4-closed-loop"]["detail"]["per_sensor"]["position"]
    assert t4c["gbp"]["tracking_rmse_over_kf_lqr"] < 1.2 and t4c["gbp"]["velocity_estimate_rmse_over_kf"] < 1.2
    assert t4c["gbp carry=belief (ablation)"]["velocity_estimate_rmse_over_kf"] > 5
