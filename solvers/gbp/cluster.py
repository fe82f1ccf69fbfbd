"""The ``cluster`` schedule: the robots' states of one step stacked into one chain node (a junction tree
of the time chain), the cross factors of one step inside a node, so that one exact pass solves the
linearised graph, loopy or not, means and covariances.

Nonlinear factors by Newton steps (relinearisation steps of 1 with the driver's backtracking): the pass
gives the Gauss-Newton step, and the factors' own curvature
(:meth:`~unigbp_bench.factors.Template.curvature`, the hinge's: negative, rank one, along the tangent) is
added by the Woodbury identity with the pass's own square-root factor, where the Hessian stays positive
definite (else the Gauss-Newton step is kept; :meth:`ClusterSchedule.newton_step`). Costs (R n)^3 per
step: for small teams.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.settings import GBPSettings
from unigbp_bench.solvers.chain import factor_solve
from unigbp_bench.solvers.gbp.beliefs import MessageState
from unigbp_bench.solvers.gbp.chains import ChainSystem
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.gbp.schedules import BeliefSchedule

#: The most curvature terms (active hinges) a Newton step of the ``cluster`` schedule takes on (each
#: costs one more substitution along the chain); with more the Gauss-Newton step is kept.
NEWTON_TERMS = 8
#: A Newton step needs the capacitance matrix S of the Woodbury identity (``newton_step``) no more
#: singular than this (smallest over largest absolute eigenvalue); else the Gauss-Newton step is kept.
SINGULAR = 1e-12


class ClusterSchedule(BeliefSchedule):
    """The robots of one step as one chain node, exact on the time chain (see the module docstring).

    Parameters
    ----------
    reduced, state
    cluster : ChainSystem
        The stacked chain, with its cross placements.
    """

    name = "cluster"
    suggest_cluster = False

    def __init__(self, reduced: ReducedGraph, state: MessageState, cluster: ChainSystem):
        super().__init__(reduced, state)
        self.chains = cluster
        self.cross = [eb for eb in reduced.batches if not eb.chain]
        self.scatter = [self._node_slots(k, sub, eb.dims) for eb, (k, sub) in
                        zip(self.cross, cluster.cross_placements, strict=True)]

    def _node_slots(self, k: np.ndarray, sub: np.ndarray, dims: tuple) -> tuple[np.ndarray, np.ndarray]:
        """Where a cross batch's joint goes in the stacked node unaries: flat indices into (T1, n) for
        its eta (F, D) and into (T1, n, n) for its Lambda (F, D, D), D its slots' dimensions side by side
        (each slot in robot ``sub``'s block of node ``k``)."""
        ch = self.chains
        n, nv = ch.n, ch.nv
        rows = np.concatenate([sub[:, i, None] * nv + np.arange(d) for i, d in enumerate(dims)], axis=1)  # (F, D)
        eta = k[:, None] * n + rows
        lam = (k[:, None, None] * n + rows[:, :, None]) * n + rows[:, None, :]
        return eta, lam

    def exact(self) -> bool:
        return not self.reduced.nonlinear

    def solves_linearised(self) -> bool:
        return True

    def relin_fraction(self, settings: GBPSettings) -> float:
        return 1.0

    def covariances_exact(self) -> bool:
        return True

    def iterate(self, settings: GBPSettings):
        r, ch = self.reduced, self.chains
        C, T1, q = ch.vids.shape
        nv, n = ch.nv, ch.n
        ulam = np.zeros((C, T1, q, nv, q, nv))
        diag = np.arange(q)  # every robot's prior on its block of the diagonal
        ulam[:, :, diag, :, diag, :] = np.moveaxis(r.prior_lam[ch.vids][..., :nv, :nv], 2, 0)
        ulam = ulam.reshape(C, T1, n, n)
        ueta = np.ascontiguousarray(r.prior_eta[ch.vids][..., :nv]).reshape(C, T1, n)
        for eb, (at_eta, at_lam) in zip(self.cross, self.scatter, strict=True):
            L, e = eb.joint()
            ueta[0] += np.bincount(at_eta.ravel(), e.ravel(), ueta[0].size).reshape(T1, n)
            ulam[0] += np.bincount(at_lam.ravel(), np.broadcast_to(L, at_lam.shape).ravel(),
                                   ulam[0].size).reshape(T1, n, n)
        st = self.state
        x = st.lin_point.copy()
        ch.run(ulam, ueta, st)  # nothing in an iteration reads the per-robot marginals: finish()
        if settings.newton and r.nonlinear and np.all(st.informed[ch.vids.reshape(-1)]):
            self.newton_step(x)
        return st.means.copy(), st.informed.copy(), np.zeros(r.graph.n_variables, dtype=bool)

    def next_step(self, grad: np.ndarray) -> float:
        """max |G^-1 grad| by substitution with the last pass's square-root factor of G (the
        Gauss-Newton Hessian where that pass linearised; the hinges' curvature left out): the size of
        the step the next iteration would take from the current means, without its pass."""
        ch = self.chains
        T1 = ch.vids.shape[1]
        w = grad[ch.vids.reshape(-1), :ch.nv].reshape(1, T1, ch.n)
        _, bel, cond, _ = ch.out
        return float(np.abs(factor_solve(cond[0], bel[0, T1 - 1], w)).max())

    def curvature_terms(self, x: np.ndarray):
        """The nonlinear cross factors' curvature at padded values ``x`` as rank-one terms of the
        energy's Hessian, c_j w_j w_j^T with w_j inside one node: (node (m,), w (m, n), c (m,))."""
        r, ch = self.reduced, self.chains
        nv, n = ch.nv, ch.n
        nodes, vecs, coefs = [], [], []
        for eb, (k, sub) in zip(self.cross, ch.cross_placements, strict=True):
            b = r.graph.batches[eb.index]
            if eb.linear:
                continue
            xs = eb.split(eb.slot_values(x))
            live = np.flatnonzero(np.any(b.template.residual(xs, b.params) != 0.0, axis=1))
            if live.size == 0:  # no factor with a residual (every hinge out of contact): no curvature term
                continue
            xs, b = [v[live] for v in xs], b.subset(live)
            terms = b.template.curvature(xs, b.params)
            if terms is None:
                continue
            sc, v = terms
            c = np.einsum("fab,fb->fa", b.W, b.template.residual(xs, b.params)) * sc  # (F, d)
            f, a = np.nonzero(c)
            w = np.zeros((f.size, n))
            for i in range(2):
                cols = sub[live[f], i, None] * nv + np.arange(eb.dims[i])
                np.add.at(w, (np.arange(f.size)[:, None], cols), v[f, a, eb.offs[i]:eb.offs[i + 1]])
            nodes.append(k[live[f]])
            vecs.append(w)
            coefs.append(c[f, a])
        if not nodes:
            return np.zeros(0, dtype=np.int64), np.zeros((0, n)), np.zeros(0)
        return np.concatenate(nodes), np.concatenate(vecs), np.concatenate(coefs)

    def newton_step(self, x: np.ndarray) -> bool:
        """Turn the pass's Gauss-Newton step from ``x`` (the linearisation point) into a Newton step.

        The pass solved G delta_gn = -grad E(x), G the Gauss-Newton Hessian (the linearised graph's
        precision). The exact Hessian is H = G + W C W^T, C = diag(c_j), W's columns w_j (one node
        each, :meth:`curvature_terms`), and by the Woodbury identity

            delta = H^-1 G delta_gn = delta_gn - Z S^-1 W^T delta_gn,  Z = G^-1 W,  S = C^-1 + W^T Z,

        Z by substitution with the pass's own square-root factor of G (:func:`~..chain.factor_solve`,
        all terms at once). H is positive definite exactly when S has as many negative eigenvalues as
        C (Haynsworth's inertia additivity); otherwise, when S is singular to ``SINGULAR`` relative, or
        with more than ``NEWTON_TERMS`` terms, the Gauss-Newton step stays. The means of ``state``
        become x + delta; returns whether they did.
        """
        ch, st = self.chains, self.state
        node, w, c = self.curvature_terms(x)
        m = c.size
        if m == 0 or m > NEWTON_TERMS:
            return False
        C, T1, q = ch.vids.shape
        nv, n = ch.nv, ch.n
        rhs = np.zeros((m, T1, n))
        rhs[np.arange(m), node] = w
        _, bel, cond, _ = ch.out
        Z = factor_solve(cond[0], bel[0, T1 - 1], rhs)
        WZ = np.einsum("an,ban->ab", w, Z[:, node])
        S = np.diag(1.0 / c) + 0.5 * (WZ + WZ.T)
        eig = np.linalg.eigvalsh(S)
        if (np.count_nonzero(eig < 0.0) != np.count_nonzero(c < 0.0)
                or np.abs(eig).min() <= SINGULAR * np.abs(eig).max()):
            return False  # H indefinite, or so near singular that the step would be meaningless
        ids = ch.vids.reshape(-1)
        x_node = x[ids, :nv].reshape(T1, n)
        step = st.means[ids, :nv].reshape(T1, n) - x_node
        y = np.linalg.solve(S, np.einsum("an,an->a", w, step[node]))
        st.means[ids, :nv] = (x_node + step - np.einsum("a,atn->tn", y, Z)).reshape(-1, nv)
        return True

    def finish(self) -> None:
        """Each robot's marginal belief (canonical form) from the last stacked pass's node covariances,
        about the current means (a Newton step's, where one was taken)."""
        ch, st = self.chains, self.state
        mean = st.means[ch.vids.reshape(-1), :ch.nv]
        q, nv = ch.vids.shape[2], ch.nv
        ids = ch.vids.reshape(-1)
        cov = ch.node_covariance()  # (C, T1, n, n)
        blk = np.stack([cov[:, :, a * nv:(a + 1) * nv, a * nv:(a + 1) * nv] for a in range(q)], axis=2)
        blk = blk.reshape(-1, nv, nv)
        lam = np.linalg.solve(blk, np.broadcast_to(np.eye(nv), blk.shape))
        st.bel_lam[ids, :nv, :nv] = 0.5 * (lam + np.swapaxes(lam, 1, 2))
        st.bel_eta[ids, :nv] = np.einsum("fij,fj->fi", st.bel_lam[ids, :nv, :nv], mean.reshape(-1, nv))

    def covariance(self, vids) -> np.ndarray:
        vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
        ch = self.chains
        cov = ch.node_covariance()
        nv = ch.nv
        k, a = ch.node[vids], ch.sub[vids]
        lo = a[:, None] * nv + np.arange(nv)
        return cov[0, k[:, None, None], lo[:, :, None], lo[:, None, :]]
