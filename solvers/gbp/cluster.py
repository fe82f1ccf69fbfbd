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
curvature included. Costs (R n)^3 per step: for small teams.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from unigbp_bench.graph.ir import FactorBatch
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


@dataclass
class Coordinates:
    """The nonlinear factors of one batch that a coordinate step takes on (see
    :meth:`ClusterSchedule.coordinate_step`), with what it needs of them: the batch, their coordinates
    at the linearisation point (p0 (F, k)) and at the pass's minimum (p_gn (F, k)), and the quadratic the
    pass linearised their energy to, in p: q(p) = c0 + g0 . (p - p0) + 0.5 (p - p0)^T Hq (p - p0), from
    the residual rho0 (F, d) and its Jacobian J0 (F, d, k) at p0 (c0 a number, g0 (F, k), Hq (F, k, k)).
    ``trials`` holds the batch repeated for :meth:`values` at several points at once."""

    batch: FactorBatch
    p0: np.ndarray
    p_gn: np.ndarray
    c0: float
    g0: np.ndarray
    Hq: np.ndarray
    trials: dict

    @classmethod
    def at(cls, batch: FactorBatch, p0: np.ndarray, p_gn: np.ndarray) -> Coordinates:
        rho0, J0, _ = batch.template.in_coordinates(p0, batch.params)
        w_rho0 = np.einsum("fab,fb->fa", batch.W, rho0)
        return cls(batch, p0, p_gn, 0.5 * float(np.einsum("fa,fa->", rho0, w_rho0)),
                   np.einsum("fak,fa->fk", J0, w_rho0), np.einsum("fak,fab,fbl->fkl", J0, batch.W, J0), {})

    def psi(self, p: np.ndarray):
        """sum_f psi_f(p_f), its gradient (F, k) and its Hessian (F, k, k) at coordinates p (F, k): the
        factors' energy 0.5 rho^T W rho less the quadratic q (on the side of a kink that p is on)."""
        b = self.batch
        rho, J, H = b.template.in_coordinates(p, b.params)
        w_rho = np.einsum("fab,fb->fa", b.W, rho)
        dp = p - self.p0
        Hq_dp = np.einsum("fkl,fl->fk", self.Hq, dp)
        value = (0.5 * float(np.einsum("fa,fa->", rho, w_rho)) - self.c0
                 - float(np.einsum("fk,fk->", self.g0 + 0.5 * Hq_dp, dp)))
        grad = np.einsum("fak,fa->fk", J, w_rho) - self.g0 - Hq_dp
        hess = np.einsum("fak,fab,fbl->fkl", J, b.W, J) + np.einsum("fa,fakl->fkl", w_rho, H) - self.Hq
        return value, grad, hess

    def values(self, p: np.ndarray) -> np.ndarray:
        """sum_f psi_f at each of T points p (T, F, k), (T,): one evaluation of the batch repeated T times."""
        T, F, k = p.shape
        if T not in self.trials:
            self.trials[T] = self.batch.subset(np.tile(np.arange(F), T))
        b = self.trials[T]
        rho = b.template.in_coordinates(p.reshape(T * F, k), b.params, derivatives=False)[0].reshape(T, F, -1)
        e = 0.5 * np.einsum("tfa,fab,tfb->t", rho, self.batch.W, rho)
        dp = p - self.p0
        return e - self.c0 - np.einsum("tfk,fk->t", dp, self.g0) - 0.5 * np.einsum("tfk,fkl,tfl->t", dp, self.Hq, dp)


def minimise_in_coordinates(parts: list[Coordinates], L: np.ndarray) -> np.ndarray | None:
    """Minimise F(s) = 0.5 |s|^2 + sum psi(p), p = p_gn + L s (the factors' K coordinates side by side,
    batch by batch; L (K, r), L L^T = M); returns the minimiser s (r,), or None where it found none.

    F is C^1 and piecewise smooth: a hinge's energy changes its formula at contact. Newton's method
    on the piece the current point is on (the exact Hessian I + L^T (d^2 psi / dp^2) L, shifted to be
    positive definite where it is not: the hinge's curvature is negative along the tangent), with
    Armijo backtracking on F itself, so that a step may cross a kink; a step whose predicted decrease
    is below F's rounding is taken whole (Newton's quadratic phase). From whichever of s = 0 (the
    pass's minimum) and the linearisation point's coordinates has the lower F. The backtracking's
    trial steps (1, 1/2, ... 2^-39) are evaluated together, and the first that passes is taken.
    """
    spans, start = [], 0
    for c in parts:
        spans.append((start, start + c.p0.size, c.p0.shape))
        start += c.p0.size
    p_gn = np.concatenate([c.p_gn.ravel() for c in parts])
    K = p_gn.size
    blocks = []
    for lo, _, (F, k) in spans:
        blk = lo + np.arange(F)[:, None] * k + np.arange(k)  # (F, k): the factor's rows
        blocks.append((blk[:, :, None], blk[:, None, :]))

    def at(s):  # F(s), its gradient and its Hessian
        value, grads, hess = 0.5 * s @ s, [], np.zeros((K, K))
        p = p_gn + L @ s
        for c, (lo, hi, shape), blk in zip(parts, spans, blocks, strict=True):
            v, g, h = c.psi(p[lo:hi].reshape(shape))
            value += v
            grads.append(g.ravel())
            hess[blk] = h
        return value, s + L.T @ np.concatenate(grads), L.T @ hess @ L

    def values(S):  # F at each row of S (T, r)
        p = p_gn + S @ L.T
        return 0.5 * np.einsum("tr,tr->t", S, S) + sum(
            c.values(p[:, lo:hi].reshape(len(S), *shape)) for c, (lo, hi, shape) in zip(parts, spans, strict=True))

    # the linearisation point's coordinates: L's columns are orthogonal, L^T L diagonal
    from_x = (L.T @ (np.concatenate([c.p0.ravel() for c in parts]) - p_gn)) / np.einsum("kr,kr->r", L, L)
    zero = np.zeros(L.shape[1])
    start_at = values(np.stack([from_x, zero]))
    s = from_x if start_at[0] < start_at[1] else zero
    state = at(s)
    alphas = 0.5 ** np.arange(40)
    for _ in range(INNER_ITERS):
        value, grad, curv = state
        lam, V = np.linalg.eigh(curv + np.eye(s.size))
        shift = 0.0 if lam[0] > 0.0 else 1e-12 * lam[-1] - 2.0 * lam[0]
        step = -V @ ((V.T @ grad) / (lam + shift))
        slope, alpha = float(grad @ step), 1.0
        below_rounding = -slope <= 1e-13 * (1.0 + abs(value))  # the decrease the step predicts
        if below_rounding and np.abs(step).max() <= INNER_TOL * (1.0 + np.abs(s).max()):
            return s
        if not below_rounding:
            passed = np.flatnonzero(values(s + alphas[:, None] * step) <= value + 1e-4 * alphas * slope)
            if not passed.size:
                return None  # no decrease along a descent direction: F's rounding, far from a minimum
            alpha = alphas[passed[0]]
        s = s + alpha * step
        state = at(s)
    return None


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
        P (k, D)); None when one of them has no :meth:`~unigbp_bench.factors.Template.coordinates`."""
        r, out = self.reduced, []
        for eb, (k, sub) in zip(self.cross, self.chains.cross_placements, strict=True):
            if eb.linear:
                continue
            b = r.graph.batches[eb.index]
            P = b.template.coordinates()
            if P is None:
                return None
            out.append((eb, b, k, sub, P))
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
        method (:func:`minimise_in_coordinates`) minimises it, from the point that ``x`` projects to or
        from x_gn, whichever is lower, so the energy does not rise above that at ``x``. The factors taken
        on are those with a residual at x or at x_gn, and those the new point brings into contact (then
        solved again); with more than ``MAX_CONTACTS`` of them, a nonlinear factor without coordinates,
        or no minimum found (and, after ``GIVE_UP`` of those in a row, for the rest of the solve), the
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
            rows, parts = [], []
            for (eb, b, k, sub, P), f, p0, p1 in zip(batches, sel, at_x, at_gn, strict=True):
                if f.size == 0:
                    continue
                kk = P.shape[0]
                w = np.zeros((f.size, kk, T1, n))  # P_f placed in its node: the rows of P
                for i, d in enumerate(eb.dims):
                    cols = sub[f, i, None] * nv + np.arange(d)  # (F, d)
                    w[np.arange(f.size)[:, None, None], np.arange(kk)[None, :, None], k[f][:, None, None],
                      cols[:, None, :]] += P[None, :, eb.offs[i]:eb.offs[i + 1]]
                rows.append(w.reshape(-1, T1, n))
                parts.append(Coordinates.at(b.subset(f), p0[f], p1[f]))
            w = np.concatenate(rows)
            Z = factor_solve(cond[0], bel[0, T1 - 1], w)
            lam, V = np.linalg.eigh(np.einsum("atn,btn->ab", w, Z))  # M, symmetric
            keep = lam > RANK_TOL * lam[-1]  # three robots' relative positions at a step are dependent
            if not np.isfinite(lam).all() or not keep.any():
                return False
            s = minimise_in_coordinates(parts, V[:, keep] * np.sqrt(lam[keep]))
            if s is None:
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
