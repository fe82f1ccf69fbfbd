"""One window of a spec compiled into GTSAM's factors: :func:`compile_window` and its result,
:class:`SpecFactorGraph`.

Owns the compiled window (the factor graph, every key in one fixed stacked order, the hinge pairs, the
largest precision), the conversions between GTSAM's values and that stacked vector, the window's
arguments and initial values (:func:`window_args`, :func:`initial_index`, :func:`initial_flat`), and the
match of the compiled variables to an IR graph's by (robot, kind, step)
(:meth:`SpecFactorGraph.ir_positions`): a variable that one side has and the other has not is an error.
The factors themselves are built by :mod:`unigbp_bench.solvers.gtsam_spec.native`.
"""

from __future__ import annotations

import functools
from dataclasses import dataclass, field

import gtsam
import numpy as np

from unigbp_bench.graph import Graph
from unigbp_bench.solvers.gtsam_backend import SolverError
from unigbp_bench.solvers.gtsam_spec.native import (
    Frame,
    add_fixed_factors,
    add_window_factors,
    build_frame,
    hinge_radius,
)
from unigbp_bench.spec import Spec


@dataclass
class SpecFactorGraph:
    """One window of a spec as GTSAM factors (the forms are listed in :mod:`unigbp_bench.solvers.gtsam_spec`).

    Attributes
    ----------
    graph : gtsam.NonlinearFactorGraph
        Every linear factor (native factors and ``LinearContainerFactor``), soft and hard.
    hard : list
        The indices in ``graph`` of the hard (``Constrained``) dynamics factors.
    initial : gtsam.Values
        Initial values: x and r at the reference / seed, u at 0, y at its measurement.
    keys : dict (robot, kind, step) -> int
        The GTSAM key of every variable.
    order : ndarray of int
        All keys, sorted: the order of the stacked vectors the package works in.
    dims : ndarray of int
        The dimension of each key of ``order``.
    hinge_keys : ndarray of int (P, 2)
        The state keys (x_i,k, x_j,k) of each collision hinge.
    radius, sigma_collision : float
    n : int
        State dimension (the hinge reads the first two components).
    max_precision : float
        The largest entry of any factor's precision (chooses QR over Cholesky above ``QR_ABOVE``).
    window_factors : int
        How many of ``graph``'s factors, its last ones, move with the window (start prior, clamped-input
        dynamics, tracking / reference priors, sensor priors); the others are the same in every window
        of the same structure.
    frame : Frame
        The variables of the window's structure (what a :class:`~unigbp_bench.solvers.gtsam_spec.WindowCache`
        builds later windows on).
    """

    graph: gtsam.NonlinearFactorGraph
    hard: list
    initial: gtsam.Values
    keys: dict
    order: np.ndarray
    dims: np.ndarray
    hinge_keys: np.ndarray
    radius: float
    sigma_collision: float
    n: int
    max_precision: float
    window_factors: int = 0
    _offsets: np.ndarray | None = field(default=None, repr=False)
    frame: Frame | None = field(default=None, repr=False)

    @property
    def offsets(self) -> np.ndarray:
        """Start of each key's block in the stacked vector (and its length, last)."""
        if self._offsets is None:
            self._offsets = np.concatenate([[0], np.cumsum(self.dims)]).astype(np.int64)
        return self._offsets

    @functools.cached_property
    def key_list(self) -> list:
        """``order`` as a list of Python ints (what GTSAM's calls take)."""
        return [int(k) for k in self.order]

    @functools.cached_property
    def _where(self) -> dict:
        return {k: i for i, k in enumerate(self.key_list)}

    def flat(self, values) -> np.ndarray:
        """A ``gtsam.Values`` / ``VectorValues`` as one vector in ``order``."""
        if isinstance(values, gtsam.VectorValues):
            return np.asarray(values.vector(self.key_list), dtype=np.float64)
        parts = []
        chars = sorted({chr(gtsam.Symbol(int(k)).chr()) for k in self.order})
        for c in chars:  # Values keep sorted keys; one C++ call per kind
            parts.append(np.asarray(gtsam.utilities.extractVectors(values, c), dtype=np.float64).ravel())
        return np.concatenate(parts)

    def vector_values(self, flat: np.ndarray) -> gtsam.VectorValues:
        """A stacked vector in ``order`` as a ``gtsam.VectorValues``."""
        return self._filled(gtsam.VectorValues(), flat)

    def values(self, flat: np.ndarray) -> gtsam.Values:
        """A stacked vector in ``order`` as a ``gtsam.Values``."""
        return self._filled(gtsam.Values(), flat)

    def zero(self) -> gtsam.Values:
        """Every variable at 0: ``graph`` is linear about it, so its linearisation there is exact."""
        return self.values(np.zeros(int(self.offsets[-1])))

    def _filled(self, out, flat: np.ndarray):
        o = self.offsets
        for i, k in enumerate(self.order):
            out.insert(int(k), np.ascontiguousarray(flat[o[i]:o[i + 1]]))
        return out

    def state_index(self, keys: np.ndarray) -> np.ndarray:
        """Start of each state key's block in the stacked vector."""
        pos = np.searchsorted(self.order, np.asarray(keys, dtype=np.uint64).ravel())
        return self.offsets[pos].reshape(np.shape(keys))

    def ir_positions(self, graph: Graph, n_factors: int | None = None) -> np.ndarray:
        """For each variable of the IR graph ``graph``, the index of its key in ``order`` (matched by
        (robot, kind, step)).

        Raises :class:`~unigbp_bench.solvers.gtsam_backend.SolverError` when the two compilations do not
        have the same variables, of the same dimensions, and the same number of factors (``n_factors``,
        default this graph's factors and hinges).
        """
        rob, kind, step = graph.robot, graph.kind, graph.step
        pos = np.empty(graph.n_variables, dtype=np.int64)
        where = self._where
        for v in range(graph.n_variables):
            key = self.keys.get((int(rob[v]), str(kind[v]), int(step[v])))
            if key is None:
                raise SolverError(f"the IR graph has variable {(int(rob[v]), str(kind[v]), int(step[v]))}, the "
                                  "independent compilation of the spec has not")
            pos[v] = where[key]
        bad = np.flatnonzero(self.dims[pos] != np.asarray(graph.dim, dtype=np.int64))
        if bad.size:
            v = int(bad[0])
            raise SolverError(f"variable {(int(rob[v]), str(kind[v]), int(step[v]))}: dimension {graph.dim[v]} in "
                              f"the IR, {self.dims[pos[v]]} in the independent compilation")
        if len(self.keys) != graph.n_variables:
            raise SolverError(f"the independent compilation has {len(self.keys)} variables, the IR graph "
                              f"{graph.n_variables}")
        factors = self.graph.size() + len(self.hinge_keys) if n_factors is None else n_factors
        if factors != graph.n_factors:
            raise SolverError(f"the independent compilation has {factors} factors, the IR graph {graph.n_factors}")
        return pos

    def ir_index(self, pos: np.ndarray) -> np.ndarray:
        """The stacked index in ``order`` of each entry of the IR's stacked vector (its variables at
        ``pos``, from :meth:`ir_positions`)."""
        d = self.dims[pos]
        starts = np.repeat(self.offsets[pos] - np.concatenate([[0], np.cumsum(d)[:-1]]), d)
        return starts + np.arange(int(d.sum()))


def window_args(spec: Spec, N: int, starts, measurements) -> tuple[np.ndarray, np.ndarray | None]:
    """The window's starts (R, n) (default: the spec's) and its measurement mask (R, N+1) (None: no
    measurements)."""
    R, n = len(spec.robots), spec.A.shape[0]
    starts = np.array([r.start for r in spec.robots], dtype=np.float64) if starts is None else \
        np.asarray(starts, dtype=np.float64).reshape(R, n)
    mask = None if measurements is None else np.asarray(measurements["mask"], dtype=bool).reshape(R, N + 1)
    return starts, mask


def _hinge_pairs(f: Frame, collide: bool, collision_pairs) -> np.ndarray:
    R = len(f.X)
    if not (collide and R > 1):
        return np.zeros((0, 2), dtype=np.uint64)
    if collision_pairs is None:
        pairs = np.array([(i, j, k) for i in range(R) for j in range(i + 1, R) for k in f.steps[1:]],
                         dtype=np.int64).reshape(-1, 3)
    else:  # a pair at a step without a state variable (time.gaps) is left out
        pairs = np.array([p for p in np.asarray(collision_pairs, dtype=np.int64).reshape(-1, 3)
                          if int(p[2]) in f.column], dtype=np.int64).reshape(-1, 3)
    Xa = np.array(f.X, dtype=np.uint64)
    c = np.array([f.column[int(k)] for k in pairs[:, 2]], dtype=np.int64)
    return np.stack([Xa[pairs[:, 0], c], Xa[pairs[:, 1], c]], axis=1)


def initial_index(f: Frame, order: np.ndarray, offsets: np.ndarray) -> dict:
    """Where the initial values of x, r (start of each block, (R, M+1)) and y go in the stacked vector
    (keys in ``order``, blocks at ``offsets``): what :func:`initial_flat` fills."""
    pos = {int(k): int(offsets[i]) for i, k in enumerate(order)}
    grid = {name: np.array([[pos[int(k)] for k in row] for row in g], dtype=np.int64)
            for name, g in (("x", f.X), ("r", f.Rk)) if g is not None}
    return {"grid": grid, "y": [(i, k, pos[int(y)]) for (i, k), y in f.Y.items()], "total": int(offsets[-1]),
            "n": f.n}


def initial_flat(index: dict, refs: np.ndarray, measurements) -> np.ndarray:
    """The window's initial values, stacked at :func:`initial_index` ``index``: x and r at the targets
    ``refs`` (from :func:`~unigbp_bench.solvers.gtsam_spec.native.add_window_factors`), u at 0, y at its
    measurement."""
    out = np.zeros(index["total"])
    for start in index["grid"].values():
        out[start[..., None] + np.arange(index["n"])] = refs
    if index["y"]:
        z = np.asarray(measurements["z"], dtype=np.float64)
        for i, k, p in index["y"]:
            out[p:p + z.shape[-1]] = z[i, k]
    return out


def compile_window(spec: Spec, *, t0: float = 0.0, starts=None, horizon: int | None = None, measurements=None,
                   known_inputs=None, collisions: bool | None = None, objective: bool = True, start_cov=None,
                   collision_pairs=None, hard_dynamics: bool = False) -> SpecFactorGraph:
    """One window of ``spec`` as GTSAM factors: the same arguments, and the same meaning, as
    :func:`unigbp_bench.graph.compile_spec` (docs/model.md sections 2-3), built independently of it.

    ``hard_dynamics`` makes the dynamics exact constraints (``noiseModel.Constrained.All``).
    Building loops over the factors once (GTSAM's API takes one factor at a time): first those that do
    not move with the window (dynamics, effort, plan_tracking, measurement), then those that do (start
    prior, clamped-input dynamics, tracking / reference priors, sensor priors; ``window_factors``
    counts them). :class:`~unigbp_bench.solvers.gtsam_spec.WindowCache` builds the first kind once for
    repeated windows.
    """
    N = spec.horizon if horizon is None else int(horizon)
    starts, mask = window_args(spec, N, starts, measurements)
    f = build_frame(spec, N, has_u=known_inputs is None, objective=objective, mask=mask, hard_dynamics=hard_dynamics)
    fg, hard = gtsam.NonlinearFactorGraph(), []
    precisions = add_fixed_factors(f, fg, hard)
    n_fixed = fg.size()
    more, refs = add_window_factors(f, fg, hard, t0=t0, starts=starts, start_cov=start_cov,
                                    measurements=measurements, known_inputs=known_inputs)
    hinge_keys = _hinge_pairs(f, spec.collisions if collisions is None else bool(collisions), collision_pairs)
    if len(hinge_keys):
        precisions.append(spec.weights.sigma_collision ** -2)
    order = np.array(sorted(f.dims), dtype=np.uint64)
    dims = np.array([f.dims[int(k)] for k in order], dtype=np.int64)
    sg = SpecFactorGraph(graph=fg, hard=hard, initial=None, keys=f.keys, order=order, dims=dims,
                         hinge_keys=hinge_keys, radius=hinge_radius(spec),
                         sigma_collision=float(spec.weights.sigma_collision), n=f.n,
                         max_precision=max(precisions + more, default=0.0), window_factors=fg.size() - n_fixed)
    sg.initial = sg.values(initial_flat(initial_index(f, order, sg.offsets), refs, measurements))
    f.fixed_precision = max(precisions, default=0.0)
    sg.frame = f
    return sg
