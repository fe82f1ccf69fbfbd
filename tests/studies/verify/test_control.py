"""T2 and T3: the eq. (25) graph by hand, and their rows in the verify run."""

import numpy as np
import pytest

from unigbp_bench.spec import load_spec
from unigbp_bench.studies.verify import paper_eq25_graph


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


@pytest.mark.slow
def test_t2_and_t3_rows(verify_claims):
    for cid in ("T2-lqr-soft", "T3-corrected"):
        assert {"gbp", "gtsam"} <= set(verify_claims[cid]["detail"])
    # the paper's literal statement fails by order 0.1-1 on its own geometry (docs/model.md#t3)
    assert verify_claims["T3-paper-literal"]["detail"]["paper_geometry_gap"] > 0.1
    series = verify_claims["T2-dlqr-limit"]["detail"]["max_abs_gain_difference_by_N"]
    assert verify_claims["T2-dlqr-limit"]["max_abs_deviation"] == max(series.values()) > 1.0  # N = 5
    assert verify_claims["T2-dlqr-limit"]["value"] == series[max(series, key=int)] < 1e-8
