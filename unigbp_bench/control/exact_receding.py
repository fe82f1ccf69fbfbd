"""The exact MAP of the GBP controller's receding windows: each window solved by GTSAM.

The same windows as the GBP controllers, step for step: the start prior is the message from the past
(:class:`~unigbp_bench.control.estimators.PastMessage`), x_0 carries step k's measurement, and the
collision factors are those of the GBP controller it stands beside. With ``LoopSettings.comms`` they
are the distributed controller's (pairs within ``comms.radius`` now, every step of the window:
:func:`~unigbp_bench.control.gbp_distributed.neighbour_window`), so each window is compiled anew;
without, every pair (the centralised controller's window), compiled once and retargeted in place.
Each window is solved by the independent GTSAM compilation of the spec
(:func:`~unigbp_bench.solvers.gtsam_spec.solve_window`), Gauss-Newton from the previous window's
solution shifted by one step (by none in a window with gaps: gbpplanner's rule, the GBP controllers'
``shift``). Beside GBP on the same windows, what differs is the inference only.
``Run.gbp_iterations`` counts Gauss-Newton iterations.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.control.gbp_distributed import neighbour_window
from unigbp_bench.control.gbp_receding import RecedingGBP
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.graph import Graph, Solution, compile_spec, retarget, shift_values
from unigbp_bench.spec import Spec

EXACT = "exact"


class ExactRecedingMAP(RecedingGBP):
    """GTSAM's MAP of each receding window (see the module docstring).

    Raises
    ------
    ValueError
        From :meth:`reset`, for another policy than ``receding`` or ``carry="belief"`` (no marginals are
        computed).
    """

    name = EXACT

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        if settings.policy != "receding" or settings.carry != "past":
            raise ValueError("the exact-MAP controller runs the receding policy carrying the message from the past")
        super().reset(spec, settings)

    def next_window(self, obs: Observation, window: dict) -> tuple[Graph, Solution]:
        """Step ``obs.k``'s window (see the module docstring) and its GTSAM solution."""
        from unigbp_bench.solvers.gtsam_spec import solve_window

        spec, s = self.spec, self.settings
        previous = self.engine
        if s.comms is not None:
            g = compile_spec(spec, horizon=s.window, collision_pairs=neighbour_window(spec, s, obs.positions),
                             **window)
        elif self.graph is None:
            g = compile_spec(spec, horizon=s.window, **window)
        else:
            g = self.graph
            retarget(g, spec, **window)
        initial = None if previous is None else shift_values(g, previous.values, self.shift)
        return g, solve_window(g, spec=spec, covariances=False, initial=initial)

    def run_window(self) -> int:
        return int(self.engine.iterations)

    def means(self, ids) -> np.ndarray:
        return self.graph.gather(self.engine.values, np.asarray(ids))
