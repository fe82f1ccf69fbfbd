"""The ``cluster`` schedule: the robots' states of one step stacked into one chain node (a junction tree
of the time chain), the cross factors of one step inside a node, so that one exact pass solves the
linearised graph, loopy or not, means and covariances.

Nonlinear factors (the hinge) by steps in their own coordinates (relinearisation steps of 1 with the
driver's backtracking): the pass gives the Gauss-Newton step, and since a hinge depends on its robots
only through their relative position (:meth:`~unigbp_bench.factors.Template.coordinates`), the exact
energy is the pass's quadratic model plus a correction in those few coordinates. Eliminating everything
else with the pass's own square-root factor leaves a problem in two unknowns per hinge, which Newton's
method solves to convergence (:meth:`ClusterSchedule.coordinate_step`): one pass and one small dense
solve reach the energy's stationary point wherever the hinges in contact are few, kinks and negative
curvature included (:func:`unigbp_bench.hinge.minimise`, its objective compiled with the hinge it
evaluates). Costs (R n)^3 per step: for small teams.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench import hinge
from unigbp_bench.factors import Collision
from unigbp_bench.settings import GBPSettings
from unigbp_bench.solvers.chain import factor_solve
from unigbp_bench.solvers.gbp.beliefs import MessageState
from unigbp_bench.solvers.gbp.chains import ChainSystem
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.gbp.schedules import BeliefSchedule

#: The most nonlinear factors (hinges in contact) a coordinate step of the ``cluster`` schedule takes
#: on; with more the Gauss-Newton step is kept. Each costs k substitutions along the chain (k its
#: coordinates) and the inner problem grows as (k m)^3: 64 hinges are 128 unknowns.
MAX_CONTACTS = 64
#: After this many coordinate steps in a row that found no minimum (stiff hinges, sigma_collision
#: near 1e-4 and below, where F is nearly flat in some directions), a solve takes Gauss-Newton steps.
GIVE_UP = 2
#: Eigenvalues of M below this fraction of its largest are a dependence of the coordinates (the
#: relative positions of three robots at one step add up to zero), not a direction to move in.
RANK_TOL = 1e-12
#: The coordinate step's inner Newton iteration: at most this many steps; converged where the Newton
#: step is below ``INNER_TOL`` (1 + max |s|), s in units of the coordinates' standard deviations under G.
INNER_ITERS = 100
INNER_TOL = 1e-10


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
        self.failures = 0  # coordinate steps in a row that found no minimum (see GIVE_UP)
        self.cross = [eb for eb in reduced.batches if not eb.chain]
        self.scatter = [self._node_slots(k, sub, eb.dims) for eb, (k, sub) in
                        zip(self.cross, cluster.cross_placements, strict=True)]
        self.coordinate_batches = self._nonlinear()  # fixed with the graph's structure

    def _nonlinear(self):
        """The nonlinear cross batches as (reduced batch, graph batch, nodes (F,), robot blocks (F, arity),
        P (k, D)); None when one of them is not a hinge (:class:`~unigbp_bench.factors.Collision`, whose
        coordinates :func:`~unigbp_bench.hinge.minimise` knows)."""
        r, out = self.reduced, []
        for eb, (k, sub) in zip(self.cross, self.chains.cross_placements, strict=True):
            if eb.linear:
                continue
            b = r.graph.batches[eb.index]
            if not isinstance(b.template, Collision):
                return None
            out.append((eb, b, k, sub, b.template.coordinates()))
        return out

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

    def start(self) -> None:
        self.failures = 0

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
            self.coordinate_step(x)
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

    def coordinate_step(self, x: np.ndarray) -> bool:
        """Turn the pass's Gauss-Newton step from ``x`` (the linearisation point) into the energy's
        minimum over the nonlinear factors' coordinates.

        Every factor that is not linear depends on its variables only through a few coordinates
        p_f = P_f x (the hinge: the relative position of its two robots). The pass solved the model
        linearised at x; its minimum is x_gn and its precision G (the Gauss-Newton Hessian). The energy
        is that model plus, for each nonlinear factor, psi_f(p_f) = e_f(p_f) - q_f(p_f): its own energy
        0.5 rho^T W rho less the quadratic the model linearised it to (zero for a hinge out of contact
        at x). With M = P G^-1 P^T (substitutions with the pass's own square-root factor, Z = G^-1 P^T)
        and a square root M = L L^T (from its eigenvectors: the coordinates may be dependent), minimising
        over the rest of x at fixed p leaves

            F(s) = 0.5 |s|^2 + sum_f psi_f(p_f),  p = P x_gn + L s,    x = x_gn + Z M^+ L s

        exact, in at most as many unknowns as the factors have coordinates (two per hinge): Newton's
        method (:func:`~unigbp_bench.hinge.minimise`) minimises it, from the point that ``x``
        projects to or from x_gn, whichever is lower, so the energy does not rise above that at ``x``. The
        factors taken on are those with a residual at x or at x_gn, and those the new point brings into
        contact (then solved again); with more than ``MAX_CONTACTS`` of them, a nonlinear factor other than
        the hinge, or no minimum found (and, after ``GIVE_UP`` of those in a row, for the rest of the solve), the
        Gauss-Newton step stays. The means of ``state`` become the new point; returns whether they did.
        """
        batches = self.coordinate_batches
        if not batches or self.failures >= GIVE_UP:
            return False
        ch, st = self.chains, self.state
        C, T1, q = ch.vids.shape
        nv, n = ch.nv, ch.n
        ids = ch.vids.reshape(-1)
        x_gn = st.means.copy()
        _, bel, cond, _ = ch.out

        def coords(point):  # (p_f (F, k) of every batch) at padded values
            return [eb.slot_values(point) @ P.T for eb, _, _, _, P in batches]

        def touching(ps):  # (F,) the factors with a residual at coordinates ps, per batch
            return [np.any(b.template.in_coordinates(p, b.params, derivatives=False)[0] != 0.0, axis=1)
                    for (_, b, _, _, _), p in zip(batches, ps, strict=True)]

        at_x, at_gn = coords(x), coords(x_gn)
        taken = [a | g for a, g in zip(touching(at_x), touching(at_gn), strict=True)]
        while True:
            sel = [np.flatnonzero(t) for t in taken]
            m = sum(f.size for f in sel)
            if m == 0 or m > MAX_CONTACTS:
                return False
            rows, p0, p_gn, w, numbers = [], [], [], [], []
            for (eb, b, k, sub, P), f, at_f, gn_f in zip(batches, sel, at_x, at_gn, strict=True):
                if f.size == 0:
                    continue
                kk = P.shape[0]
                w_f = np.zeros((f.size, kk, T1, n))  # P_f placed in its node: the rows of P
                for i, d in enumerate(eb.dims):
                    cols = sub[f, i, None] * nv + np.arange(d)  # (F, d)
                    w_f[np.arange(f.size)[:, None, None], np.arange(kk)[None, :, None], k[f][:, None, None],
                        cols[:, None, :]] += P[None, :, eb.offs[i]:eb.offs[i + 1]]
                rows.append(w_f.reshape(-1, T1, n))
                p0.append(at_f[f])
                p_gn.append(gn_f[f].ravel())
                w.append(b.W[f, 0, 0])
                numbers.append(np.broadcast_to(b.template.kernel_numbers(), (f.size, 4)))
            rows = np.concatenate(rows)
            Z = factor_solve(cond[0], bel[0, T1 - 1], rows)
            lam, V = np.linalg.eigh(np.einsum("atn,btn->ab", rows, Z))  # M, symmetric
            keep = lam > RANK_TOL * lam[-1]  # three robots' relative positions at a step are dependent
            if not np.isfinite(lam).all() or not keep.any():
                return False
            radius, fx, fy, d_eps = np.ascontiguousarray(np.concatenate(numbers).T)
            s, ok = hinge.minimise(np.ascontiguousarray(V[:, keep] * np.sqrt(lam[keep])), np.concatenate(p_gn),
                                   np.concatenate(p0), np.concatenate(w), radius, fx, fy, d_eps, INNER_ITERS,
                                   INNER_TOL)
            if not ok:
                self.failures += 1  # no minimum found: the Gauss-Newton step stays
                return False
            self.failures = 0
            # the x that minimises the model at the coordinates p = P x_gn + L s: x_gn + Z M^+ (p - P x_gn)
            x_node = x_gn[ids, :nv].reshape(T1, n) + np.einsum("a,atn->tn", V[:, keep] @ (s / np.sqrt(lam[keep])), Z)
            point = x_gn.copy()
            point[ids, :nv] = x_node.reshape(-1, nv)
            new = [t & ~old for t, old in zip(touching(coords(point)), taken, strict=True)]
            if not any(v.any() for v in new):
                st.means = point
                return True
            taken = [t | v for t, v in zip(taken, new, strict=True)]

    def finish(self) -> None:
        """Each robot's marginal belief (canonical form) from the last stacked pass's node covariances,
        about the current means (a coordinate step's, where one was taken)."""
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
