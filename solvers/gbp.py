"""The in-house, vectorised Gaussian Belief Propagation engine.

Data layout (chosen for batched NumPy, no per-factor Python loop in an iteration):

* Every variable's belief is stored padded to the largest variable dimension Dv: ``eta`` (V, Dv),
  ``lam`` (V, Dv, Dv). Padding coordinates carry an identity prior and are never coupled.
* Unary *linear* factors never change their message, so they are folded once into a constant
  prior on their variable. Every other factor passes messages.
* All factor-to-variable messages live in two global arrays, ``msg_eta`` (S, Dv) and ``msg_lam``
  (S, Dv, Dv), one row per (factor, slot); a batch of F factors with k slots owns F*k
  consecutive rows. Beliefs are the prior plus a sparse incidence matrix times the messages.

One factor-to-variable message (Ortiz et al., "A visual introduction to GBP", eqs. in canonical
form), for a factor f with joint (eta_f, Lambda_f) and target slot j:

    Lambda_{f->j} = Lambda_jj - Lambda_jo (Lambda_oo + blockdiag(Lambda_{o->f}))^+ Lambda_oj
    eta_{f->j}    = eta_j     - Lambda_jo (Lambda_oo + blockdiag(Lambda_{o->f}))^+ (eta_o + eta_{o->f})

with the variable-to-factor messages Lambda_{o->f} = belief_o - Lambda_{f->o} (likewise eta). A
linear factor rho = J v - b with precision W has Lambda_f = J^T W J and eta_f = J^T W b; a
nonlinear one is linearised at the current belief means v0: Lambda_f = J^T W J,
eta_f = J^T W (J v0 - rho(v0)). Damping with factor beta (0 = none) replaces each new message by
(1 - beta) new + beta old in both eta and Lambda; it leaves the fixed points unchanged.

Schedules:

* ``flood``: every message from the previous iteration's beliefs, all at once (synchronous).
* ``sweep``: forward in time, then backward, updating beliefs after each time step; factors of one
  step are processed together across robots. Within a step, factors whose variables all share the
  step come first on the way forward and last on the way back. Exact on trees in one pass.

Leaves: a variable in exactly one multi-variable linear factor (u in the dynamics, r in the planning
tracking factor, y in the measurement) sends it a constant message, its prior. The factor absorbs it
once (Schur complement with the leaf's prior); factors left with one variable become priors. The
leaves' beliefs are recovered from their factor after solving (``_recover_leaves``).
"""

from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import scipy.sparse as sp

from unigbp_bench.graph import Graph, Solution
from unigbp_bench.solvers.linalg import RTOL, eliminate, psd_solve

SCHEDULES = ("sweep", "flood")


#: The stiffest precision the engine accepts (see ``unigbp_bench.spec.MIN_SIGMA``).
MAX_PRECISION = 1e12


class GBPDivergence(RuntimeError):
    """GBP went wrong: non-finite numbers, an indefinite belief, or a growing change of the means.

    Attributes
    ----------
    iteration : int
        The iteration at which it was detected.
    reason : str
    """

    def __init__(self, iteration: int, reason: str, hint: str):
        self.iteration, self.reason, self.hint = iteration, reason, hint
        super().__init__(f"GBP diverged at iteration {iteration}: {reason}. Try: {hint}")


@dataclass
class _Batch:
    """Engine-side state of one message-passing factor batch.

    The joint of a factor is laid out in padded slots of Dv coordinates each. For every target
    slot j the joint is stored permuted so that the other slots come first (in ``others[j]``
    order) and j last: ``Lp`` (F, k, D, D) and ``ep`` (F, k, D), D = k Dv. Eliminating the first
    (k - 1) Dv coordinates of all k copies at once gives the k messages of every factor.
    """

    index: int  # position in graph.batches
    ids: np.ndarray  # (F, k)
    slots: np.ndarray  # (F, k) rows in the global message arrays
    linear: bool
    real: np.ndarray  # (D_real,) padded joint coordinates of the real ones
    perms: np.ndarray  # (k, D) per target: padded joint coordinates, others first, target last
    others: np.ndarray  # (k, k - 1)
    dims: tuple = ()
    Lp: np.ndarray = None
    ep: np.ndarray = None
    L: np.ndarray = None  # the joint in real coordinates (F, D_real, D_real), for the energy
    e: np.ndarray = None


@dataclass
class _Absorbed:
    """A linear factor that absorbed its leaf variable (see ``GBP.__init__``)."""

    index: int  # position in graph.batches
    leaf: int  # the leaf's slot
    keep: list  # the other slots
    L: np.ndarray  # the factor's own joint (F, D, D), real coordinates
    e: np.ndarray
    batch: _Batch | None = None  # the message-passing batch on the kept slots (None: it became a prior)
    reduced: tuple = None  # the Schur complement onto the kept slots


class GBP:
    """Vectorised GBP on a :class:`~unigbp_bench.graph.Graph`.

    Parameters
    ----------
    graph : Graph
    damping : float
        Message damping beta in [0, 1).
    relinearise_every : int
        Re-linearise nonlinear factors at the current belief means every this many iterations.
    relin_step : float
        Move the linearisation point this fraction of the way to the belief means, in (0, 1].
    line_search : bool
        Halve the step to a new linearisation point (up to 3 times) until the true energy does
        not grow, else take the smallest. A global test: without it the rule is purely local, and
        a full step can cycle between hinge active sets (measured on exp2).
    rtol : float
        Relative pivot tolerance of the eliminations (see :mod:`.linalg`).

    Examples
    --------
    >>> engine = GBP(graph)
    >>> sol = engine.solve(schedule="sweep", tol=1e-9)  # doctest: +SKIP
    """

    def __init__(self, graph: Graph, damping: float = 0.0, relinearise_every: int = 1,
                 relin_step: float = 0.5, line_search: bool = True, rtol: float = RTOL):
        if not 0.0 <= damping < 1.0:
            raise ValueError(f"damping must be in [0, 1), got {damping}")
        if not 0.0 < relin_step <= 1.0:
            raise ValueError(f"relin_step must be in (0, 1], got {relin_step}")
        self.graph, self.damping, self.relinearise_every, self.rtol = graph, damping, relinearise_every, rtol
        self.relin_step, self.line_search = relin_step, line_search
        self.nonlinear = any(not b.template.linear for b in graph.batches)
        for b in graph.batches:
            stiff = float(np.max(np.linalg.eigvalsh(b.W))) if len(b) else 0.0
            if stiff > MAX_PRECISION * (1 + 1e-9):
                raise GBPDivergence(0, f"factor '{b.name}' has precision {stiff:.3g} > {MAX_PRECISION:g}: float64 "
                                    "message passing would lose the weaker directions next to it (silently)",
                                    "sigmas >= 1e-6; exact constraints belong to GTSAM (--hard-dynamics)")
        V = graph.n_variables
        self.vdim = np.asarray(graph.dim, dtype=np.int64)
        self.Dv = Dv = int(self.vdim.max())
        self.offsets = graph.offsets
        self.vstep = np.asarray(graph.step, dtype=np.int64)

        pad = np.arange(Dv)[None, :] >= self.vdim[:, None]  # (V, Dv)
        self.real = ~pad
        # unary linear factors: a constant prior per variable (set_prior may replace it)
        self.unary_eta = np.zeros((V, Dv))
        self.unary_lam = np.zeros((V, Dv, Dv))
        self.unary_lam[:, np.arange(Dv), np.arange(Dv)] = pad.astype(float)
        x0 = graph.init
        multi = []
        for bi, b in enumerate(graph.batches):
            t = b.template
            if t.arity == 1 and t.linear:
                L, e = self._canonical(b, x0)
                d = t.dims[0]
                np.add.at(self.unary_lam[:, :d, :d], b.var_ids[:, 0], L)
                np.add.at(self.unary_eta[:, :d], b.var_ids[:, 0], e)
            else:
                multi.append(bi)
        # leaves: variables in exactly one multi-variable factor (u, r, y). A linear factor absorbs
        # its leaf once (the leaf's message to it is its constant prior): dynamics (x, u, x) passes
        # messages as (x, x); plan_tracking (x, r) and measurement (y, x) become priors on x.
        uses = np.zeros(V, dtype=np.int64)
        for bi in multi:
            np.add.at(uses, graph.batches[bi].var_ids.ravel(), 1)
        self.is_leaf = np.zeros(V, dtype=bool)
        self.absorbed: list[_Absorbed] = []
        self.batches: list[_Batch] = []
        n_slots = 0
        for bi in multi:
            b = graph.batches[bi]
            t = b.template
            L, e = self._canonical(b, x0)
            leaf = next((j for j in range(t.arity) if np.all(uses[b.var_ids[:, j]] == 1)), None)
            if t.linear and leaf is not None:
                ab = _Absorbed(bi, leaf, [j for j in range(t.arity) if j != leaf], L, e)
                self.is_leaf[b.var_ids[:, leaf]] = True
                self.absorbed.append(ab)
                if len(ab.keep) == 1:
                    continue
                ids, dims = b.var_ids[:, ab.keep], tuple(t.dims[j] for j in ab.keep)
            else:
                ids, dims = b.var_ids, t.dims
            eb = self._new_batch(bi, ids, dims, t.linear, n_slots)
            n_slots += eb.slots.size
            if leaf is not None and t.linear:
                ab.batch = eb
            else:
                self._set_joint(eb, L, e)
            self.batches.append(eb)

        self.n_slots = n_slots
        self.msg_eta = np.zeros((n_slots, Dv))
        self.msg_lam = np.zeros((n_slots, Dv, Dv))
        slot_var = np.zeros(n_slots, dtype=np.int64)
        for eb in self.batches:
            slot_var[eb.slots.ravel()] = eb.ids.ravel()
        self.incidence = sp.csr_matrix((np.ones(n_slots), (slot_var, np.arange(n_slots))),
                                       shape=(V, n_slots))
        self.active = self.real & ~self.is_leaf[:, None]  # coordinates the messages determine
        self._absorb_leaves()  # sets the priors and beliefs
        self.means = self._init_padded(x0)
        self.lin_point = self.means.copy()  # where the nonlinear factors are linearised
        self._lost = None  # a list while counting pivots that lost information
        self._schedule = self._sweep_order()

    # --- set-up helpers ------------------------------------------------------------------
    def _new_batch(self, index: int, ids: np.ndarray, dims: tuple, linear: bool, first_slot: int) -> _Batch:
        F, k = ids.shape
        Dv = self.Dv
        slots = first_slot + np.arange(F * k).reshape(F, k)
        real = np.concatenate([j * Dv + np.arange(d) for j, d in enumerate(dims)])
        others = np.array([[o for o in range(k) if o != j] for j in range(k)], dtype=np.int64)
        perms = np.array([np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in [*others[j], j]])
                          for j in range(k)])
        return _Batch(index, ids, slots, linear, real, perms, others.reshape(k, k - 1), dims)

    def _leaf_joint(self, ab: _Absorbed, incoming=None):
        """The absorbed factor's joint with its leaf's prior (and optional incoming messages on the
        kept slots), permuted so that the kept slots come first and the leaf last."""
        b = self.graph.batches[ab.index]
        dims = b.template.dims
        offs = np.concatenate([[0], np.cumsum(dims)])
        order = np.concatenate([np.arange(offs[j], offs[j + 1]) for j in [*ab.keep, ab.leaf]])
        M = ab.L[:, order[:, None], order[None, :]].copy()
        h = ab.e[:, order].copy()
        leaf_ids, dl = b.var_ids[:, ab.leaf], dims[ab.leaf]
        M[:, -dl:, -dl:] += self.unary_lam[leaf_ids, :dl, :dl]
        h[:, -dl:] += self.unary_eta[leaf_ids, :dl]
        if incoming is not None:
            pos = 0
            for j, (lam, eta) in zip(ab.keep, incoming, strict=True):
                d = dims[j]
                M[:, pos:pos + d, pos:pos + d] += lam[:, :d, :d]
                h[:, pos:pos + d] += eta[:, :d]
                pos += d
        return M, h, dl

    def _absorb_leaves(self):
        """Eliminate every absorbed leaf from its factor (with the leaf's current prior) and rebuild
        the priors: unary factors plus the absorbed factors that became unary."""
        self.prior_lam, self.prior_eta = self.unary_lam.copy(), self.unary_eta.copy()
        for ab in self.absorbed:
            M, h, dl = self._leaf_joint(ab)
            n = M.shape[1]
            perm = np.r_[n - dl:n, 0:n - dl]  # the leaf first: eliminate it
            S, s = eliminate(M[:, perm[:, None], perm[None, :]], h[:, perm], dl, self.rtol)
            ab.reduced = (S, s)
            if ab.batch is not None:
                self._set_joint(ab.batch, S, s)
            else:
                kept = self.graph.batches[ab.index].var_ids[:, ab.keep[0]]
                d = S.shape[1]
                np.add.at(self.prior_lam[:, :d, :d], kept, S)
                np.add.at(self.prior_eta[:, :d], kept, s)
        self._beliefs_from_messages()

    def _recover_leaves(self):
        """Beliefs and means of the absorbed leaves, from their factor and its other variables."""
        for ab in self.absorbed:
            b = self.graph.batches[ab.index]
            if ab.batch is not None:
                eb = ab.batch
                inc = [(self.bel_lam[eb.ids[:, p]] - self.msg_lam[eb.slots[:, p]],
                        self.bel_eta[eb.ids[:, p]] - self.msg_eta[eb.slots[:, p]]) for p in range(len(ab.keep))]
            else:
                kept = b.var_ids[:, ab.keep[0]]
                S, s = ab.reduced
                d = S.shape[1]
                lam, eta = self.bel_lam[kept].copy(), self.bel_eta[kept].copy()
                lam[:, :d, :d] -= S
                eta[:, :d] -= s
                inc = [(lam, eta)]
            M, h, dl = self._leaf_joint(ab, inc)
            Sl, sl = eliminate(M, h, M.shape[1] - dl, self.rtol)
            leaf = b.var_ids[:, ab.leaf]
            self.bel_lam[leaf, :dl, :dl] = Sl
            self.bel_eta[leaf, :dl] = sl
            mu, informed, _ = psd_solve(Sl, sl, self.rtol)
            self.means[leaf, :dl] = np.where(informed[:, None], mu, self.means[leaf, :dl])

    def _init_padded(self, flat: np.ndarray) -> np.ndarray:
        out = np.zeros((self.graph.n_variables, self.Dv))
        cols = self.offsets[:-1, None] + np.arange(self.Dv)
        out[self.real] = flat[cols[self.real]]
        return out

    def _flat(self, padded: np.ndarray) -> np.ndarray:
        return padded[self.real]

    def _canonical(self, b, flat_values: np.ndarray):
        """Joint (Lambda_f (F, D, D), eta_f (F, D)) of batch ``b`` linearised at ``flat_values``."""
        t = b.template
        xs = [self.graph.gather(flat_values, b.var_ids[:, j]) for j in range(t.arity)]
        J = np.concatenate(t.jacobians(xs, b.params), axis=2)  # (F, d, D)
        WJ = b.W @ J
        L = np.swapaxes(J, 1, 2) @ WJ
        if t.linear:
            rhs = np.asarray(b.params["b"], dtype=np.float64)
        else:
            x0 = np.concatenate(xs, axis=1)
            rhs = np.einsum("fdk,fk->fd", J, x0) - t.residual(xs, b.params)
        e = np.einsum("fdk,fd->fk", WJ, rhs)
        return L, e

    def _set_joint(self, eb: _Batch, L: np.ndarray, e: np.ndarray):
        """Store a factor joint (real coordinates) padded and permuted for every target slot."""
        F, k = eb.ids.shape
        D = k * self.Dv
        eb.L, eb.e = L, e
        Lpad = np.zeros((F, D, D))
        Lpad[:, eb.real[:, None], eb.real[None, :]] = L
        epad = np.zeros((F, D))
        epad[:, eb.real] = e
        eb.Lp = Lpad[:, eb.perms[:, :, None], eb.perms[:, None, :]]  # (F, k, D, D)
        eb.ep = epad[:, eb.perms]  # (F, k, D)

    def _sweep_order(self):
        """[(batch, factor indices)] in forward order; reversed with inter/intra swapped going back."""
        fwd = []
        T = int(self.vstep.max()) + 1 if len(self.vstep) else 0
        groups = {}
        for eb in self.batches:
            st = self.vstep[eb.ids]
            t0, intra = st.min(axis=1), st.max(axis=1) == st.min(axis=1)
            for t in np.unique(t0):
                for flag in (True, False):
                    sel = np.flatnonzero((t0 == t) & (intra == flag))
                    if sel.size:
                        groups.setdefault((int(t), flag), []).append((eb, sel))
        for t in range(T):
            fwd += groups.get((t, True), []) + groups.get((t, False), [])
        bwd = []
        for t in range(T - 1, -1, -1):
            bwd += groups.get((t, False), []) + groups.get((t, True), [])
        return fwd, bwd

    # --- the message kernel --------------------------------------------------------------
    def _beliefs_from_messages(self):
        S, Dv = self.n_slots, self.Dv
        summed = self.incidence @ self.msg_lam.reshape(S, Dv * Dv)
        self.bel_lam = self.prior_lam + summed.reshape(-1, Dv, Dv)
        self.bel_eta = self.prior_eta + self.incidence @ self.msg_eta

    def _messages(self, eb: _Batch, sel):
        """New messages of the factors ``sel`` of a batch to all their slots (damped)."""
        ids, slots = eb.ids[sel], eb.slots[sel]
        old_eta, old_lam = self.msg_eta[slots], self.msg_lam[slots]  # (F, k, Dv[, Dv])
        inc_eta = self.bel_eta[ids] - old_eta
        inc_lam = self.bel_lam[ids] - old_lam
        M = eb.Lp[sel].copy()  # (F, k, D, D)
        h = eb.ep[sel].copy()
        F, k, D = h.shape
        Dv = self.Dv
        for p in range(k - 1):  # the incoming messages of the other slots, on the diagonal
            o = eb.others[:, p]
            M[:, :, p * Dv:(p + 1) * Dv, p * Dv:(p + 1) * Dv] += inc_lam[:, o]
            h[:, :, p * Dv:(p + 1) * Dv] += inc_eta[:, o]
        S, s = eliminate(M.reshape(F * k, D, D), h.reshape(F * k, D), (k - 1) * Dv, self.rtol, self._lost)
        new_lam = S.reshape(F, k, Dv, Dv)
        new_eta = s.reshape(F, k, Dv)
        if self.damping:
            beta = self.damping
            new_eta = (1 - beta) * new_eta + beta * old_eta
            new_lam = (1 - beta) * new_lam + beta * old_lam
        return slots, new_eta, new_lam, old_eta, old_lam

    def _relinearise(self):
        """Move the linearisation point towards the belief means and re-linearise.

        The step is ``relin_step`` times (means - point). With ``line_search`` the step is halved
        (at most 3 times) until the true energy (:meth:`energy`) at the new point is no larger than at the
        old one; when none is, the smallest step is taken (as the GTSAM Gauss-Newton loop does).
        """
        if not self.nonlinear:
            return
        step = self.means - self.lin_point
        alpha = self.relin_step
        if self.line_search:
            e0 = self.energy(self.lin_point)
            for _ in range(3):
                if self.energy(self.lin_point + alpha * step) <= e0:
                    break
                alpha *= 0.5
        self._relinearise_at(self.lin_point + alpha * step)

    def _relinearise_at(self, point: np.ndarray):
        self.lin_point = point
        flat = self._flat(point)
        for eb in self.batches:
            if not eb.linear:
                self._set_joint(eb, *self._canonical(self.graph.batches[eb.index], flat))

    def iterate_flood(self):
        """One synchronous iteration: all messages from the current beliefs."""
        updates = [self._messages(eb, slice(None)) for eb in self.batches]
        for slots, ne, nl, _, _ in updates:
            self.msg_eta[slots] = ne
            self.msg_lam[slots] = nl
        self._beliefs_from_messages()

    def iterate_sweep(self):
        """One forward-backward pass in time, beliefs updated after every step."""
        for order in self._schedule:
            for eb, sel in order:
                slots, ne, nl, oe, ol = self._messages(eb, sel)
                self.msg_eta[slots] = ne
                self.msg_lam[slots] = nl
                ids = eb.ids[sel].ravel()
                np.add.at(self.bel_eta, ids, (ne - oe).reshape(-1, self.Dv))
                np.add.at(self.bel_lam, ids, (nl - ol).reshape(-1, self.Dv, self.Dv))

    # --- changing a running graph (the closed loop) ---------------------------------------
    def set_prior(self, vids, lam: np.ndarray, eta: np.ndarray):
        """Replace the constant prior (the sum of unary linear factors) of variables ``vids``.

        ``lam`` (len(vids), d, d) and ``eta`` (len(vids), d) in canonical form; beliefs follow.
        """
        vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
        d = int(self.vdim[vids[0]])
        self.unary_lam[vids, :d, :d] = lam
        self.unary_eta[vids, :d] = eta
        self._absorb_leaves()

    def factor_keys(self, shift: int = 0) -> list:
        """Per message-passing batch: a key per factor, (template, ((robot, kind, step - shift), ...))."""
        g = self.graph
        rob, kind, step = np.asarray(g.robot), np.asarray(g.kind), self.vstep
        out = []
        for eb in self.batches:
            name = g.batches[eb.index].name
            ids = eb.ids
            out.append([(name, tuple(zip(rob[row].tolist(), kind[row].tolist(), (step[row] - shift).tolist(),
                                         strict=True))) for row in ids])
        return out

    def warm_start(self, prev: GBP, shift: int = 1):
        """Start from a previous window's state, ``shift`` steps earlier (receding horizon).

        Messages of factors present in both windows, and the means and linearisation point of
        shared variables, are copied; the rest start empty / at the graph's initial values.
        """
        rows = {}
        for eb, keys in zip(prev.batches, prev.factor_keys(shift), strict=True):
            for f, key in enumerate(keys):
                rows[key] = eb.slots[f]
        dst, src = [], []
        for eb, keys in zip(self.batches, self.factor_keys(0), strict=True):
            for f, key in enumerate(keys):
                old = rows.get(key)
                if old is not None:
                    dst.append(eb.slots[f])
                    src.append(old)
        if dst:
            dst, src = np.concatenate(dst), np.concatenate(src)
            self.msg_eta[dst] = prev.msg_eta[src]
            self.msg_lam[dst] = prev.msg_lam[src]
        pg, g = prev.graph, self.graph
        new, old = [], []
        for v in range(g.n_variables):
            key = (g.robot[v], g.kind[v], g.step[v] + shift)
            if key in pg._index:
                new.append(v)
                old.append(pg._index[key])
        if new:
            self.means[new] = prev.means[old]
            self.lin_point[new] = prev.lin_point[old]
        self._relinearise_at(self.lin_point)
        self._beliefs_from_messages()

    # --- beliefs ---------------------------------------------------------------------------
    def belief_means(self):
        """(means (V, Dv), informed (V,), indefinite (V,)) of the current beliefs."""
        mu, informed, indefinite = psd_solve(self.bel_lam, self.bel_eta, self.rtol)
        # keep the last point where unknown; leaves are recovered from their factor (_recover_leaves)
        mu = np.where((informed & ~self.is_leaf)[:, None], mu, self.means)
        return mu, informed, indefinite

    def energy(self, padded: np.ndarray) -> float:
        """The energy GBP minimises at padded values, up to a constant, with the leaves minimised out:
        the priors 0.5 x^T Lambda x - eta^T x, the linear joints 0.5 x_f^T Lambda_f x_f - eta_f^T x_f,
        and 0.5 rho^T W rho of every nonlinear factor."""
        x = np.where(self.active, padded, 0.0)
        total = float(0.5 * np.einsum("vi,vij,vj->", x, self.prior_lam, x) - np.einsum("vi,vi->", self.prior_eta, x))
        for eb in self.batches:
            xf = np.concatenate([x[eb.ids[:, p], :d] for p, d in enumerate(eb.dims)], axis=1)
            if eb.linear:
                total += float(0.5 * np.einsum("fi,fij,fj->", xf, eb.L, xf) - np.einsum("fi,fi->", eb.e, xf))
            else:
                b = self.graph.batches[eb.index]
                offs = np.concatenate([[0], np.cumsum(eb.dims)])
                rho = b.template.residual([xf[:, offs[p]:offs[p + 1]] for p in range(len(eb.dims))], b.params)
                total += 0.5 * float(np.einsum("fi,fij,fj->", rho, b.W, rho))
        return total

    def _check_fixed_point(self, it: int, hint: str):
        """At convergence no elimination may have dropped a direction that had information.

        Early on a zeroed pivot is a variable no message has reached; at a fixed point every
        variable is informed, so a zeroed pivot means float64 lost a weak direction next to a
        stiff one and the messages settled on a wrong answer. One more flood iteration counts them.
        (It is a backstop: cancellation without a zeroed pivot goes unseen, which is why
        precisions above ``MAX_PRECISION`` are refused up front; measured there: sigma_dynamics =
        1e-7 next to R = 1 gave inputs off by 2.4 that looked converged.)
        """
        self._lost = []
        self.iterate_flood()
        if sum(self._lost):
            raise GBPDivergence(it, f"the means settled, but {sum(self._lost)} elimination pivot(s) lost their "
                                "information: the precisions are too far apart for float64 message passing",
                                "sigmas >= 1e-6 next to unit weights, or --solver gtsam --hard-dynamics")
        self._lost = None

    def covariance(self, vids) -> np.ndarray:
        """Marginal covariances (len(vids), d, d) of some variables of one dimension d."""
        vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
        d = int(self.vdim[vids[0]])
        lam = self.bel_lam[vids][:, :d, :d]
        try:
            cov = np.linalg.solve(lam, np.broadcast_to(np.eye(d), lam.shape))
        except np.linalg.LinAlgError:
            raise GBPDivergence(-1, "a belief precision is singular (a variable no factor determines)",
                                "check the graph: every variable needs a prior or a path to one") from None
        return 0.5 * (cov + np.swapaxes(cov, 1, 2))

    def covariances(self) -> list:
        """Marginal covariances of the beliefs, one (d, d) array per variable."""
        out = [None] * self.graph.n_variables
        for d in np.unique(self.vdim):
            sel = np.flatnonzero(self.vdim == d)
            out_d = self.covariance(sel)
            for v, c in zip(sel, out_d, strict=True):
                out[v] = c
        return out

    # --- the driver ------------------------------------------------------------------------
    def solve(self, schedule: str = "sweep", max_iters: int = 2000, tol: float = 1e-9,
              covariances: bool = True, raise_on_divergence: bool = True, callback=None) -> Solution:
        """Iterate until the belief means change by less than ``tol`` (max abs) or ``max_iters``.

        Parameters
        ----------
        schedule : {"sweep", "flood"}
        max_iters : int
            Iterations (a sweep iteration is one forward-backward pass).
        tol : float
            Convergence threshold on max |mean change| between iterations.
        covariances : bool
            Also return marginal covariances.
        callback : callable, optional
            ``callback(iteration, flat_means)`` after each iteration (e.g. to record errors).

        Raises
        ------
        GBPDivergence
            Non-finite numbers, an indefinite belief precision, or a change of the means that
            grows by orders of magnitude (the message names the iteration and what to try).
        """
        if schedule not in SCHEDULES:
            raise ValueError(f"schedule must be one of {SCHEDULES}, got {schedule!r}")
        step = self.iterate_sweep if schedule == "sweep" else self.iterate_flood
        hint = ("damping 0.5 (--damping 0.5)" if self.damping < 0.5 else "more damping (--damping 0.8)") + \
            (", or the sweep schedule" if schedule == "flood" else "")
        t_start = time.perf_counter()
        history, converged, delta, it = [], False, np.inf, 0
        scale = 1.0 + float(np.max(np.abs(self.means))) if self.means.size else 1.0
        for it in range(1, max_iters + 1):
            if (it - 1) % self.relinearise_every == 0:
                self._relinearise()
            step()
            mu, informed, indefinite = self.belief_means()
            informed, indefinite = informed | self.is_leaf, indefinite & ~self.is_leaf
            if not (np.all(np.isfinite(mu)) and np.all(np.isfinite(self.bel_lam))):
                raise GBPDivergence(it, "non-finite belief", hint)
            if np.any(indefinite):
                if raise_on_divergence:
                    raise GBPDivergence(it, f"{int(indefinite.sum())} belief precision(s) not positive "
                                        "definite (the graph is not walk-summable under this schedule)", hint)
            delta = float(np.max(np.abs(mu - self.means)[self.active])) if self.active.any() else 0.0
            self.means = mu
            history.append(delta)
            if callback is not None:
                self._recover_leaves()
                callback(it, self._flat(self.means))
            # a nonlinear fixed point also needs the linearisation point to have caught up
            lag = float(np.max(np.abs(mu - self.lin_point)[self.active])) if self.nonlinear else 0.0
            if delta < tol and lag < tol and np.all(informed):
                converged = True
                break
            if raise_on_divergence and it >= 10 and delta > 1e6 * scale and delta > 1e4 * min(history):
                raise GBPDivergence(it, f"the change of the means grew to {delta:.3g}", hint)
        if converged:
            self._check_fixed_point(it, hint)
        self._recover_leaves()
        cov = self.covariances() if covariances else None
        return Solution(graph=self.graph, values=self._flat(self.means), cov=cov, iterations=it,
                        converged=converged, final_change=delta, seconds=time.perf_counter() - t_start,
                        solver=f"gbp-{schedule}", history=history)


def solve_gbp(graph: Graph, schedule: str = "sweep", max_iters: int = 2000, tol: float = 1e-9,
              damping: float = 0.0, relinearise_every: int = 1, relin_step: float = 0.5,
              line_search: bool = True, covariances: bool = True, callback=None) -> Solution:
    """Build the engine and solve; the time reported includes building it."""
    t0 = time.perf_counter()
    engine = GBP(graph, damping=damping, relinearise_every=relinearise_every, relin_step=relin_step,
                 line_search=line_search)
    sol = engine.solve(schedule=schedule, max_iters=max_iters, tol=tol, covariances=covariances,
                       callback=callback)
    sol.seconds = time.perf_counter() - t0
    return sol
