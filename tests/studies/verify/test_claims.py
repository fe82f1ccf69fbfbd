"""A claim's verdict follows from its kind and its figure."""

import numpy as np

from unigbp_bench.studies.verify import Claim


def test_claim_kinds_decide_ok():
    assert Claim("a", "", "must-hold", 1e-9, 1e-8, 1).ok
    assert not Claim("a", "", "must-hold", 1e-7, 1e-8, 1).ok
    assert Claim("a", "", "must-fail", 0.4, 1e-8, 1).ok
    assert not Claim("a", "", "must-fail", 1e-12, 1e-8, 1).ok
    assert Claim("a", "", "report", 0.3, None, 1).ok and not Claim("a", "", "report", np.nan, None, 1).ok
