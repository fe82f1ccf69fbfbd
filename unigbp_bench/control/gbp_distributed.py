"""The distributed GBP controller: the receding window run by the robots over a network.

Each control step the neighbours are found from the robots' true positions (k-d tree,
``comms.radius``) and the window has collision factors between neighbours only: they appear and
disappear as robots come in and out of range. The window shifts in place at every step (retargeted, its
messages, means and linearisation points moved one step, its network drawn anew for this step:
:meth:`~unigbp_bench.solvers.distributed.DistributedGBP.shift`); when the neighbours changed, its hinge
batch takes the new pairs' factors in place: the hinges of pairs still in range keep their messages,
those of new pairs start empty, those of pairs out of range go, and nothing is compiled again. Only the
first window (or one after a step without any neighbours) is compiled and a new
:class:`~unigbp_bench.solvers.distributed.DistributedGBP` built, warm-started from the previous one where
there is one. A window with gaps shifts by none (gbpplanner's rule, the centralised controller's
``shift``). A message still in flight (``comms.delay``) when the window moves is lost. Estimation, carry
and the action are the centralised controller's (:class:`~unigbp_bench.control.gbp_receding.RecedingGBP`).
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.control.gbp_receding import RecedingGBP
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.graph import Graph, collision_rewired, compile_spec, retarget
from unigbp_bench.solvers.distributed import DistributedGBP, neighbour_pairs
from unigbp_bench.spec import Spec

#: The per-robot counters of each step's engine report recorded in ``Run.comms``.
RECORDED = ("messages_external", "bytes_external", "messages_external_received", "messages_internal",
            "neighbours", "blackout")


def neighbour_window(spec: Spec, settings: LoopSettings, positions: np.ndarray) -> np.ndarray | None:
    """The collision rows (i, j, k) of a distributed window: every step k = 1..N of the pairs within
    ``settings.comms.radius`` of each other at ``positions`` (R, 2) (m); None without collisions."""
    if not spec.collisions or spec.n_robots < 2:
        return None
    return neighbour_pairs(positions, settings.comms.radius, settings.window)


def _any(pairs: np.ndarray | None) -> bool:
    return pairs is not None and len(pairs) > 0


def _same(a: np.ndarray | None, b: np.ndarray | None) -> bool:
    return (a is None and b is None) or (a is not None and b is not None and np.array_equal(a, b))


class DistributedRecedingGBP(RecedingGBP):
    """The distributed receding-window GBP controller (see the module docstring).

    Its ``Run.comms`` holds, per control step k and robot (arrays (K+1, R)): ``messages_external``,
    ``bytes_external`` (sent), ``messages_external_received``, ``messages_internal``, ``neighbours``,
    ``blackout``, from each step's :meth:`DistributedGBP.report`.
    """

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        if settings.comms is None or settings.policy != "receding":
            raise ValueError("the distributed GBP controller runs the receding policy with comms settings")
        super().reset(spec, settings)
        self.pairs = None
        self.counts = {key: [] for key in RECORDED}

    def next_window(self, obs: Observation, window: dict) -> tuple[Graph, DistributedGBP]:
        """Step ``obs.k``'s window with collision factors between the robots within ``comms.radius``
        of each other now (every step of the window): the previous window shifted in place
        (:meth:`DistributedGBP.shift`), its hinges rewired when the neighbours changed; compiled anew and
        warm-started from the previous one where either has no hinge; either way its new last step seeded
        by :meth:`extend_plan`."""
        spec, s = self.spec, self.settings
        pairs = neighbour_window(spec, s, obs.positions)
        same = _same(pairs, self.pairs)
        if self.engine is not None and (same or (_any(pairs) and _any(self.pairs))):
            retarget(self.graph, spec, **window)
            if self.shift == 1:
                self.extend_plan(self.graph)
            collisions = None if same else collision_rewired(self.graph, pairs)
            self.pairs = pairs
            self.engine.shift(self.graph, obs.k, obs.positions, steps=self.shift, collisions=collisions)
            return self.graph, self.engine
        self.pairs = pairs
        g = compile_spec(spec, horizon=s.window, collision_pairs=pairs, **window)
        if self.engine is not None and self.shift == 1:
            self.extend_plan(g)
        engine = DistributedGBP(g, s.gbp_settings(spec), comms=s.comms, positions=obs.positions, step=obs.k)
        if self.engine is not None:
            engine.warm_start(self.engine, shift=self.shift)
        return g, engine

    def solved(self, obs: Observation) -> None:
        rep = self.engine.report()
        for key in RECORDED:
            self.counts[key].append(rep[key])

    def record(self) -> dict:
        return {**super().record(), "comms": {key: np.array(v) for key, v in self.counts.items()}}
