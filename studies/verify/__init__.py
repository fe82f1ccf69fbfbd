"""``unigbp-bench verify``: Theorem 1 of the paper, claim by claim (docs/model.md#5-theorem-1-claim-by-claim, T0-T5).

Each claim is a :class:`Claim` with a kind:

* ``must-hold``: ok when the largest deviation is <= the tolerance (checked with GBP and GTSAM);
* ``must-fail``: ok when the claim is shown false (deviation > tolerance);
* ``report``: a measured series, ok when it ran.

``run_verify`` writes ``verify.json`` and ``verify.md`` (a walkthrough with figures) and returns the
claims; the CLI exits 0 when every claim is ok.

The package in parts, each a module:

* :mod:`.claims`: :class:`Claim`, the cases every family runs on (:class:`Cases`, :data:`SWAP`,
  :data:`GBP_SWAP`) and the helpers several families share.
* :mod:`.backends`: T0, GBP against GTSAM on every linear graph.
* :mod:`.estimation`: T1, the MAP against the Kalman filter and RTS smoother, open and closed loop.
* :mod:`.control`: T2, the MAP inputs against the LQR; T3, the paper's eq. (25) graph.
* :mod:`.joint`: T4, joint estimation and control against certainty equivalence, open and closed loop.
* :mod:`.distributed`: T5, distributed GBP on a network.
* :mod:`.outputs`: the table rows, verdicts, figures, walkthrough and the files written.
* :mod:`.run`: the stages, their executor, the cache and the command.
"""

from unigbp_bench.studies.verify.backends import backend_deviation, estimation_windows, t0_claims
from unigbp_bench.studies.verify.claims import (
    GBP_SWAP,
    SWAP,
    TOL,
    Cases,
    Claim,
    deviation,
    loop_settings,
    position_sensor,
    simulate_measurements,
    with_weights,
)
from unigbp_bench.studies.verify.control import paper_eq25_graph, t2_claims, t3_claims
from unigbp_bench.studies.verify.distributed import T5_SIZES, T5_TOL, t5_claims
from unigbp_bench.studies.verify.estimation import t1_claims, t1_closed_loop_claims
from unigbp_bench.studies.verify.joint import t4_claims, t4_closed_loop_claims
from unigbp_bench.studies.verify.outputs import VERDICTS, WALKTHROUGH, claim_rows, write_outputs
from unigbp_bench.studies.verify.run import STAGES, cached_claims, run_claims, run_verify

__all__ = ["Claim", "Cases", "TOL", "SWAP", "GBP_SWAP", "deviation", "with_weights", "position_sensor",
           "simulate_measurements", "loop_settings", "backend_deviation", "estimation_windows", "t0_claims",
           "t1_claims", "t1_closed_loop_claims", "t2_claims", "paper_eq25_graph", "t3_claims", "t4_claims",
           "t4_closed_loop_claims", "T5_TOL", "T5_SIZES", "t5_claims", "VERDICTS", "WALKTHROUGH", "claim_rows",
           "write_outputs", "STAGES", "run_claims", "cached_claims", "run_verify"]
