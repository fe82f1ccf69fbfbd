"""Repeated windows of one spec: what does not move between them, built once (:class:`WindowCache`), and
the kept caches, one per window structure (:func:`window_cache`).

A receding planner keeps its spec, horizon, collision pairs and kinds of variables from one control step
to the next; only t0, the starts (and ``start_cov``), the measurements and the clamped inputs change. A
:class:`WindowCache` builds and linearises the factors that do not move once
(:func:`~unigbp_bench.solvers.gtsam_spec.compile_window` builds them first, then the window's own),
eliminates the inputs once, and per window adds only the start and reference priors and eliminates every
variable no hinge touches; each Gauss-Newton iteration then eliminates only the states with the active
hinges (multifrontal, GTSAM's COLAMD ordering) and back-substitutes. The same linear system as a fresh
compile (tested), the same loop (:func:`~unigbp_bench.solvers.gtsam_spec.optimizer.gauss_newton`).

Most of the iterations are where hinges are active, whatever the start; a start at the previous plan
moved one step (``initial=``, :func:`unigbp_bench.graph.shift_values`) saves iterations over a closed loop.
"""

from __future__ import annotations

import weakref
from collections import OrderedDict

import gtsam
import numpy as np

from unigbp_bench.graph import Graph
from unigbp_bench.settings import GTSAMSettings
from unigbp_bench.solvers.gtsam_backend import QR_ABOVE, SolverError
from unigbp_bench.solvers.gtsam_spec.compiler import (
    SpecFactorGraph,
    compile_window,
    initial_flat,
    initial_index,
    window_args,
)
from unigbp_bench.solvers.gtsam_spec.native import add_window_factors
from unigbp_bench.solvers.gtsam_spec.optimizer import Energy, Result, gauss_newton, soft_factors, sparse_rows
from unigbp_bench.spec import Spec


class WindowCache:
    """Repeated windows of one spec and one window structure, solved by the backtracking Gauss-Newton
    loop with what does not move built once.

    Built once from a first :func:`~unigbp_bench.solvers.gtsam_spec.compile_window`: the keys and their
    order, GTSAM's linearisation of the factors that do not move (dynamics, effort, plan_tracking,
    measurement: one ``linearize`` call), their whitened sparse rows for the energy, the hinge pairs and
    the index maps of the initial values. Each window then adds only its own factors
    (:func:`~unigbp_bench.solvers.gtsam_spec.native.add_window_factors`, R (N + 2) here: start and
    reference priors), linearised by GTSAM in one call, and the loop runs as in
    :func:`~unigbp_bench.solvers.gtsam_spec.optimize` on the same linear system a fresh
    ``compile_window`` gives (tests/solvers/gtsam_spec/test_cache.py checks both on sequences of
    windows).

    Attributes
    ----------
    spec : Spec
    layout : SpecFactorGraph
        The first window's compilation: the keys, their order, the hinge pairs.
    fixed : gtsam.GaussianFactorGraph
        The factors that do not move, linearised.
    fresh : bool
        Whether its own first window is still to be solved (:meth:`solve` with ``window=None``).
    """

    def __init__(self, spec: Spec, sg: SpecFactorGraph):
        self.spec, self.layout = spec, sg
        f = sg.frame
        lin = sg.graph.linearize(f.zero)  # every factor is linear: exact
        n_fixed = sg.graph.size() - sg.window_factors
        hard = set(sg.hard)
        self.fixed, fixed_soft = gtsam.GaussianFactorGraph(), gtsam.GaussianFactorGraph()
        self.first = gtsam.GaussianFactorGraph()  # the first window's own factors
        for i in range(lin.size()):
            (self.fixed if i < n_fixed else self.first).push_back(lin.at(i))
            if i < n_fixed and i not in hard:
                fixed_soft.push_back(lin.at(i))
        self.first_hard = [i - n_fixed for i in sg.hard if i >= n_fixed]
        self.fixed_hard = any(i < n_fixed for i in sg.hard)
        self.fixed_rows = sparse_rows(sg, fixed_soft)
        self.first_initial = sg.flat(sg.initial)
        self.init_index = initial_index(f, sg.order, sg.offsets)
        self.n_factors = sg.graph.size() + len(sg.hinge_keys)
        # the reduction: every variable no hinge touches eliminated before the iterations. The inputs
        # (only in dynamics and effort, which do not move) once here; the rest once per window
        touched = set(int(k) for k in np.unique(sg.hinge_keys))
        inputs = [int(k) for row in (f.U or []) for k in row]
        skip = touched | set(inputs)
        self.inner = _ordering(k for k in sg.key_list if k not in skip)
        self.inputs = None  # (Bayes net of u, the fixed factors with u eliminated)
        if inputs and not hard:
            try:
                qr = f.fixed_precision > QR_ABOVE
                self.inputs = self.fixed.eliminatePartialSequential(_ordering(inputs),
                                                                    *([gtsam.EliminateQR] if qr else []))
            except RuntimeError:
                self.inputs = None  # Cholesky refused: eliminated with the rest per window
                self.inner = _ordering(k for k in sg.key_list if k not in touched)
        elif inputs:
            self.inner = _ordering(k for k in sg.key_list if k not in touched)
        self._ir = (None, 0, None)  # (a weak reference to the IR graph, its variable count, its positions)
        self.fresh = True  # its own first window not solved yet

    def solve(self, settings: GTSAMSettings, initial: np.ndarray | None = None, window: dict | None = None) -> Result:
        """The window given by ``window`` (the keywords of ``compile_window`` other than those of the
        structure; None: the first window), from ``initial`` (stacked in ``layout.order``; default the
        window's own initial values: targets / seed, u = 0, y = z)."""
        sg, f = self.layout, self.layout.frame
        if window is None:
            own, own_hard, x0, precision = self.first, self.first_hard, self.first_initial, sg.max_precision
        else:
            starts, _ = window_args(self.spec, f.N, window.get("starts"), window.get("measurements"))
            fg, own_hard = gtsam.NonlinearFactorGraph(), []
            more, refs = add_window_factors(f, fg, own_hard, t0=float(window.get("t0", 0.0)), starts=starts,
                                            start_cov=window.get("start_cov"),
                                            measurements=window.get("measurements"),
                                            known_inputs=window.get("known_inputs"))
            own = fg.linearize(f.zero)
            x0 = initial_flat(self.init_index, refs, window.get("measurements"))
            precision = max([f.fixed_precision, *more])
        lin = gtsam.GaussianFactorGraph()
        lin.push_back(self.fixed)
        lin.push_back(own)
        energy = Energy(sg, soft_factors(own, own_hard), rows=[self.fixed_rows], csr=False)
        x = x0 if initial is None else np.asarray(initial, dtype=np.float64)
        qr, project_first = precision > QR_ABOVE, self.fixed_hard or bool(own_hard)
        return gauss_newton(sg, lin, energy, x, settings, qr, project_first,
                            None if project_first else self._reduced(own, qr))

    def _reduced(self, own: gtsam.GaussianFactorGraph, qr: bool):
        """The window's system with every variable no hinge touches eliminated (see ``gauss_newton``), or
        None (hard constraints, or GTSAM refused: the whole graph each iteration, as ``optimize``)."""
        function = [gtsam.EliminateQR] if qr else []
        nets, graph = [], gtsam.GaussianFactorGraph()
        if self.inputs is not None:
            nets.append(self.inputs[0])
            graph.push_back(self.inputs[1])
        else:
            graph.push_back(self.fixed)
        graph.push_back(own)
        try:
            if self.inner.size():
                bn, graph = graph.eliminatePartialSequential(self.inner, *function)
                nets.insert(0, bn)
        except RuntimeError:
            return None
        return nets, graph

    def positions(self, graph: Graph) -> np.ndarray:
        """:meth:`SpecFactorGraph.ir_positions` of ``graph`` (kept for the graph it was last asked for)."""
        ref, count, pos = self._ir
        if ref is None or ref() is not graph or count != graph.n_variables:
            pos = self.layout.ir_positions(graph, self.n_factors)
            self._ir = (weakref.ref(graph), graph.n_variables, pos)
        elif self.n_factors != graph.n_factors:
            raise SolverError(f"the independent compilation has {self.n_factors} factors, the IR graph "
                              f"{graph.n_factors}")
        return pos


def _ordering(keys) -> gtsam.Ordering:
    out = gtsam.Ordering()
    for k in keys:
        out.push_back(int(k))
    return out


#: How many window structures :func:`window_cache` keeps (least recently used dropped first).
CACHE_SIZE = 4
_CACHES: OrderedDict = OrderedDict()
#: The window arguments that change between windows of one :class:`WindowCache`.
MOVING = ("t0", "starts", "start_cov", "measurements", "known_inputs")


def _structure(spec: Spec, hard_dynamics: bool, window: dict) -> tuple:
    """What a window shares with every other window of one :class:`WindowCache`."""
    pairs, meas = window.get("collision_pairs"), window.get("measurements")
    collisions = window.get("collisions")
    return (id(spec), spec.horizon if window.get("horizon") is None else int(window["horizon"]), bool(hard_dynamics),
            window.get("known_inputs") is None, bool(window.get("objective", True)),
            spec.collisions if collisions is None else bool(collisions),
            None if pairs is None else np.asarray(pairs, dtype=np.int64).tobytes(),
            None if meas is None else np.asarray(meas["mask"], dtype=bool).tobytes(),
            window.get("start_cov") is None)


def window_cache(spec: Spec, *, hard_dynamics: bool = False, cache: bool = True, **window) -> WindowCache:
    """The :class:`WindowCache` of this window's structure: the kept one (``cache``), else a new one
    built from ``compile_window(spec, **window)`` (kept when ``cache``)."""
    key = _structure(spec, hard_dynamics, window)
    entry = _CACHES.get(key) if cache else None
    if entry is not None and entry.spec is spec:
        _CACHES.move_to_end(key)
        return entry
    entry = WindowCache(spec, compile_window(spec, hard_dynamics=hard_dynamics, **window))
    if cache:
        _CACHES[key] = entry
        while len(_CACHES) > CACHE_SIZE:
            _CACHES.popitem(last=False)
    return entry


def clear_window_caches() -> None:
    """Forget every kept :class:`WindowCache`: the next window of each structure is compiled afresh."""
    _CACHES.clear()
