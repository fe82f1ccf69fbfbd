"""Chain systems: the reduced graph's variables as chains of nodes for the exact kernel (:mod:`..chain`).

Per-robot chains (the ``sweep`` schedule) have one variable per node: robot c's non-leaf variables
in step order. The ``cluster`` system has one chain whose node k stacks every robot's state of step
k. A chain batch (a linear pairwise factor between consecutive nodes of one robot) has its whitened
rows copied into the system's edge rows; its :class:`Placement` says where.
"""

from __future__ import annotations

from dataclasses import dataclass
from typing import NamedTuple

import numpy as np

from unigbp_bench.solvers.chain import canonical_at, chain_pass, upper_inverse
from unigbp_bench.solvers.gbp.batches import MessageBatch
from unigbp_bench.solvers.gbp.reduced import ReducedGraph


class Placement(NamedTuple):
    """Where a chain batch's F factors sit in a chain system."""

    batch: MessageBatch
    chain: np.ndarray  # (F,) the chain of each factor
    edge: np.ndarray  # (F,) its edge: between nodes edge and edge + 1
    sub: np.ndarray  # (F,) the sub-block (robot) of a stacked node
    first_row: int  # the batch's first row among an edge's rows
    swap: np.ndarray  # (F,) its slot order is (node edge + 1, node edge)


class CrossPlacement(NamedTuple):
    """Where a cross batch's F factors sit in the cluster system (inside one node)."""

    node: np.ndarray  # (F,) the node (step)
    sub: np.ndarray  # (F, 2) the sub-block (robot) of each slot


@dataclass
class ChainLayout:
    """The per-robot chains of a reduced graph: variable v is node ``node[v]`` of chain ``chain_of[v]``
    (-1: a leaf); ``vids`` (C, T1, 1) the variables of each node."""

    vids: np.ndarray
    node: np.ndarray
    chain_of: np.ndarray

    @classmethod
    def find(cls, reduced: ReducedGraph) -> ChainLayout | None:
        """Per-robot chains of the non-leaf variables, marking which batches are chain factors.

        Every robot's non-leaf variables, in step order, must have distinct steps and one dimension
        (shared by all robots) and the same count: else there is no chain layout (only ``flood`` runs).
        A linear two-slot batch is a chain factor when each of its factors links consecutive nodes
        of one robot.
        """
        V = reduced.graph.n_variables
        free = np.flatnonzero(~reduced.is_leaf)
        if free.size == 0:
            return None
        rob, st = reduced.vrobot[free], reduced.vstep[free]
        order = np.lexsort((st, rob))
        free, rob, st = free[order], rob[order], st[order]
        counts = np.bincount(rob)
        robots = np.flatnonzero(counts)
        counts = counts[robots]
        dims = reduced.vdim[free]
        if np.any(dims != dims[0]) or np.any(counts != counts[0]):
            return None
        if np.any((rob[1:] == rob[:-1]) & (st[1:] == st[:-1])):
            return None
        C, T1 = robots.size, int(counts[0])
        node = np.full(V, -1, dtype=np.int64)
        node[free] = np.tile(np.arange(T1), C)
        chain_of = np.full(V, -1, dtype=np.int64)
        chain_of[free] = np.repeat(np.arange(C), T1)
        for eb in reduced.batches:
            if eb.linear and eb.ids.shape[1] == 2:
                a, b = eb.ids[:, 0], eb.ids[:, 1]
                eb.chain = bool(np.all((chain_of[a] == chain_of[b]) & (chain_of[a] >= 0)
                                       & (np.abs(node[a] - node[b]) == 1)))
        return cls(free.reshape(C, T1, 1), node, chain_of)


class ChainSystem:
    """Chains of nodes for the exact kernel: node (c, k) stacks the variables ``vids[c, k, :]``.

    Parameters
    ----------
    reduced : ReducedGraph
    vids : ndarray, shape (C, T1, q)
    chain_of, node, sub : ndarray, shape (V,)
        Variable v sits in chain ``chain_of[v]``, node ``node[v]``, sub-block ``sub[v]``.

    The system registers with ``reduced`` so that new rows of a chain batch reach its edge rows.
    """

    def __init__(self, reduced: ReducedGraph, vids, chain_of, node, sub):
        C, T1, q = vids.shape
        self.vids = vids
        self.nv = int(reduced.vdim[vids[0, 0, 0]])
        self.node, self.sub = node, sub
        self.placements: list[Placement] = []
        self.cross_placements: list[CrossPlacement] = []
        self.out = None  # the last chain_pass outputs (mean, bel, cond, informed)
        p = 0
        for eb in reduced.batches:
            if not eb.chain:
                continue
            a, b = eb.ids[:, 0], eb.ids[:, 1]
            self.placements.append(Placement(eb, chain_of[a], np.minimum(node[a], node[b]), sub[a], p,
                                             node[a] > node[b]))
            p += eb.A.shape[1] * q
        self.rows = np.zeros((C, max(T1 - 1, 0), p, 2 * q * self.nv + 1))
        for pl in self.placements:
            self.place_rows(pl.batch)
        reduced.row_listeners.append(self)

    @property
    def n(self) -> int:
        """The dimension of one node."""
        return self.vids.shape[2] * self.nv

    def place_rows(self, eb: MessageBatch):
        """Copy a chain batch's rows into the edge rows (node order: earlier step first)."""
        for pl in self.placements:
            if pl.batch is not eb:
                continue
            nv, n = self.nv, self.n
            d = eb.A.shape[1]
            A = eb.A
            if pl.swap.any():
                A = np.where(pl.swap[:, None, None], np.concatenate([A[:, :, nv:], A[:, :, :nv]], axis=2), A)
            C, T = self.rows.shape[:2]
            flat = self.rows.reshape(C * T, *self.rows.shape[2:])  # a view
            edge = pl.chain * T + pl.edge
            stacked = self.vids.shape[2] > 1
            for av in (np.unique(pl.sub) if stacked else (0,)):  # a stacked node's sub-block (robot)
                sel = pl.sub == av if stacked else slice(None)
                r0, c0 = pl.first_row + av * d, av * nv
                flat[edge[sel], r0:r0 + d, c0:c0 + nv] = A[sel, :, :nv]
                flat[edge[sel], r0:r0 + d, n + c0:n + c0 + nv] = A[sel, :, nv:]
                flat[edge[sel], r0:r0 + d, 2 * n] = eb.c[sel]

    def run(self, ulam: np.ndarray, ueta: np.ndarray, state):
        """One exact pass with node unaries (C, T1, n, n), (C, T1, n): the means and ``informed`` of
        ``state`` (a :class:`~.beliefs.MessageState`) are written; for per-robot chains also the
        beliefs, which the cross factors' messages read next."""
        self.out = chain_pass(ulam, ueta, self.rows)
        mean, bel, _, informed = self.out
        q, nv = self.vids.shape[2], self.nv
        ids = self.vids.reshape(-1)
        state.means[ids, :nv] = mean.reshape(-1, nv)
        state.informed[ids] = np.repeat(informed.reshape(-1), q)
        if q == 1:
            canonical_at(bel.reshape(-1, nv, nv + 1), ids, state.bel_lam, state.bel_eta)

    def node_covariance(self) -> np.ndarray:
        """(C, T1, n, n) every node's covariance from the last pass."""
        bel = self.out[1]
        Rinv = upper_inverse(bel[..., :self.n])
        return Rinv @ np.swapaxes(Rinv, -1, -2)

    def pair_covariance(self, eb: MessageBatch) -> np.ndarray:
        """Pairwise belief covariance of a chain factor's two slots, from the last pass: the
        conditional p(z_k | z_{k+1}) above the belief of z_{k+1} is the pair's square-root belief,
        [[R_kk, R_k,k+1], [0, R_{k+1}]], upper triangular; its covariance is R^-1 R^-T."""
        _, bel, cond, _ = self.out
        n, nv = self.n, self.nv
        pl = next(p for p in self.placements if p.batch is eb)
        c, k, a = pl.chain, pl.edge, pl.sub
        F = c.size
        R = np.zeros((F, 2 * n, 2 * n))
        R[:, :n] = cond[c, k][:, :, :2 * n]
        R[:, n:, n:] = bel[c, k + 1][:, :, :n]
        Rinv = upper_inverse(R)
        S = Rinv @ np.swapaxes(Rinv, 1, 2)
        lo = a[:, None] * nv + np.arange(nv)
        idx = np.concatenate([lo, n + lo], axis=1)  # robot a's block at k, then at k + 1
        S = S[np.arange(F)[:, None, None], idx[:, :, None], idx[:, None, :]]
        # the factor's slot order: (k, k + 1) unless swapped
        perm = np.where(pl.swap[:, None], np.r_[nv:2 * nv, 0:nv][None], np.arange(2 * nv)[None])
        return S[np.arange(F)[:, None, None], perm[:, :, None], perm[:, None, :]]


def robot_chains(reduced: ReducedGraph, layout: ChainLayout) -> ChainSystem:
    """One chain per robot, one variable per node."""
    return ChainSystem(reduced, layout.vids, layout.chain_of, layout.node,
                       np.zeros(reduced.graph.n_variables, dtype=np.int64))


def cluster_chain(reduced: ReducedGraph, layout: ChainLayout, cross: list) -> ChainSystem:
    """One chain whose node k stacks every robot's state of step k, the ``cross`` batches inside the
    nodes (each must link variables of one step)."""
    vids = np.swapaxes(layout.vids[:, :, 0], 0, 1)[None]  # (1, T1, R)
    sub = np.zeros(reduced.graph.n_variables, dtype=np.int64)
    sub[vids[0].ravel()] = np.tile(np.arange(vids.shape[2]), vids.shape[1])
    nodes_of = [layout.node[eb.ids] for eb in cross]
    for eb, nodes in zip(cross, nodes_of, strict=True):
        if np.any(nodes < 0) or np.any(nodes != nodes[:, :1]):
            raise ValueError(f"schedule 'cluster': factor '{reduced.graph.batches[eb.index].name}' links "
                             "variables of different steps; use schedule='sweep' or 'flood'")
    ch = ChainSystem(reduced, vids, np.where(layout.node >= 0, 0, -1), layout.node, sub)
    ch.cross_placements = [CrossPlacement(nodes[:, 0], sub[eb.ids]) for eb, nodes in zip(cross, nodes_of, strict=True)]
    return ch
