"""What a solver returns: a :class:`Solution` on a graph's variables, and its :class:`Covariances`."""

from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph.ir import Graph
from unigbp_bench.spec import Spec


class Covariances:
    """Marginal covariances of a graph's variables, stored per variable dimension.

    ``cov[v]`` is variable v's (d, d) covariance; ``cov.take(ids)`` gathers an array of ids of one
    dimension at once, shape (*ids.shape, d, d); iterating gives them in variable order.
    """

    def __init__(self, dims, blocks: dict):
        self.dims = np.asarray(dims, dtype=np.int64)
        self.blocks = blocks  # d -> (V_d, d, d), in the order of np.flatnonzero(dims == d)
        self.pos = np.zeros(len(self.dims), dtype=np.int64)
        for d in blocks:
            sel = np.flatnonzero(self.dims == d)
            self.pos[sel] = np.arange(sel.size)

    @classmethod
    def from_list(cls, covs: list) -> Covariances:
        dims = [c.shape[0] for c in covs]
        blocks = {d: np.array([c for c in covs if c.shape[0] == d]) for d in set(dims)}
        return cls(dims, blocks)

    def __len__(self) -> int:
        return len(self.dims)

    def __getitem__(self, v) -> np.ndarray:
        v = int(v)
        return self.blocks[int(self.dims[v])][self.pos[v]]

    def __iter__(self):
        return (self[v] for v in range(len(self)))

    def take(self, ids) -> np.ndarray:
        ids = np.asarray(ids, dtype=np.int64)
        d = int(self.dims[ids.flat[0]])
        if np.any(self.dims[ids] != d):
            raise ValueError("take() needs variables of one dimension")
        return self.blocks[d][self.pos[ids]]


@dataclass
class Solution:
    """What a solver returns: values on a graph's variables, and how it got them.

    Read one variable with ``value(robot, kind, step)``, every step of one kind with
    ``stack(kind)`` (robots, steps, dim), the arrays ``unigbp-bench solve --out`` writes with
    ``trajectories()``. Units are the variables' own (docs/model.md, section 1: m, m/s, m/s²).

    Attributes
    ----------
    graph : Graph
    values : ndarray, shape (total_dim,)
        Means (GBP: belief means; GTSAM: the MAP estimate).
    cov : Covariances or None
        Marginal covariance of each variable, ``cov[v]`` (d, d); None when not computed.
    iterations : int
    converged : bool
    final_change : float
        The last change of the means (max abs).
    seconds : float
        Wall time of build + solve.
    solver : str
    history : list of float
        The change of the means after each iteration.
    residual : float
        First-order optimality of the answer: the gradient of the graph's energy relative to the size
        of its terms (componentwise backward error; NaN where the solver does not report it).
    phases : dict of str -> float
        Seconds per phase (``build``, ``iterate``, ``unpack`` for GBP; ``build``, ``optimize``,
        ``unpack`` for GTSAM).
    comms : dict or None
        Distributed GBP (``api.solve(..., distributed=True)``): the message and byte counters per robot
        (:meth:`~unigbp_bench.solvers.distributed.DistributedGBP.report`); None for a central solve.
    spec : Spec or None
        The spec of the problem when :func:`unigbp_bench.api.solve` was given one (a spec, a spec file,
        or ``spec=`` beside a graph), for summaries and figures; None otherwise. No backend reads it.
    """

    graph: Graph
    values: np.ndarray
    cov: Covariances | None
    iterations: int
    converged: bool
    final_change: float
    seconds: float
    solver: str
    history: list = field(default_factory=list)
    residual: float = float("nan")
    phases: dict = field(default_factory=dict)
    comms: dict | None = None
    spec: Spec | None = None

    def value(self, robot: int, kind: str, step: int) -> np.ndarray:
        """The mean of variable (robot, kind, step), shape (dim,); ``kind`` is "x", "u", "r" or "y"."""
        return self.graph.block(self.values, self.graph.id(robot, kind, step))

    def _ids(self, kind: str) -> np.ndarray:
        ids = self.graph.ids(kind)
        if np.any(ids < 0):
            raise ValueError(f"not every robot has a '{kind}' variable at every step")
        return ids

    def stack(self, kind: str) -> np.ndarray:
        """Values of one kind as (robots, steps, dim), for kinds that exist at every step."""
        ids = self._ids(kind)
        g = self.graph
        d = g.dim[int(ids.flat[0])] if ids.size else 0
        return self.values[g.offsets[ids][..., None] + np.arange(d)]

    def stack_cov(self, kind: str) -> np.ndarray:
        """Marginal covariances of one kind as (robots, steps, dim, dim); needs ``covariances=True``."""
        if self.cov is None:
            raise ValueError("covariances were not computed")
        return self.cov.take(self._ids(kind))

    def trajectories(self) -> dict:
        """x (R, N+1, n), u (R, N, m), r (R, N+1, n; planning mode), cov_x (R, N+1, n, n)."""
        steps = self.graph.get_layout().steps
        out = {k: self.stack(k) for k in ("x", "u", "r") if k in steps}
        if self.cov is not None:
            out["cov_x"] = self.stack_cov("x")
        return out

    def min_distance(self) -> float:
        """Smallest inter-robot distance of the planned states (inf for one robot)."""
        return fac.min_pair_distance(self.stack("x")[:, :, :2])[0]
