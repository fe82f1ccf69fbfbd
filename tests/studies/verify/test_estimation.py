"""T1 in the verify run: the RTS claim on both sensors with both solvers, the closed loop on every sensor
variant (the distributed controller too), and the belief-carrying ablation failing by far."""

import pytest


@pytest.mark.slow
def test_t1_rts_holds_with_both_sensors_and_both_solvers(verify_claims):
    assert {"gbp", "gtsam"} <= set(verify_claims["T1-rts"]["detail"])
    # T1 also holds with a position-only sensor (C = [I_2 0]) on every tracking case
    t1 = verify_claims["T1-rts"]["detail"]["gbp"]
    assert {k.replace("/position-sensor", "") for k in t1 if "/position-sensor/" in k} == \
        {k for k in t1 if "/position-sensor/" not in k}


@pytest.mark.slow
def test_t1_closed_loop_covers_every_sensor_variant_and_the_ablation_fails(verify_claims):
    t1c = verify_claims["T1-closed-loop"]["detail"]["max_abs_deviation_per_case"]
    assert {"exp1/position", "exp2/position/period-3", "exp3/full-state/distributed"} <= set(t1c)
    assert verify_claims["T1-closed-loop-belief-carry"]["max_abs_deviation"] > 1e-2
