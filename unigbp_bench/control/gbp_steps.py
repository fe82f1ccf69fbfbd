"""What the GBP controllers ask of the engine: one half step's iterations, and belief means."""

from __future__ import annotations

import numpy as np

from unigbp_bench.control.loop import LoopSettings
from unigbp_bench.solvers.gbp import GBP


def iterate(engine: GBP, settings: LoopSettings) -> int:
    """Run one half step's GBP iterations; returns how many ran.

    ``settings.iters`` None: to the engine's tolerance (at most its ``max_iters``); else exactly
    ``settings.iters`` iterations (tolerance 0). No covariances are computed.
    """
    if settings.iters is None:
        return engine.solve(covariances=False).iterations
    engine.solve(max_iters=settings.iters, tol=0.0, covariances=False)
    return settings.iters


def belief_means(engine: GBP, ids) -> np.ndarray:
    """The engine's current means (len(ids), d) of variables ``ids``, all of one dimension d."""
    d = int(engine.vdim[ids[0]])
    return engine.means[ids, :d]
