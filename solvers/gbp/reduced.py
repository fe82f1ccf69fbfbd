"""The reduced graph: what a factor graph of robots looks like to the engine after two set-up steps.

1. **Unary linear factors** never change their message: they are folded once into a constant prior
   on their variable (canonical form: Lambda, eta).
2. **Leaves** (a variable in exactly one multi-variable linear factor: u in the dynamics, r in the
   planning tracking factor, y in the measurement) send that factor a constant message, their prior.
   The factor absorbs its leaf once, in square-root form: its whitened rows [U J | U b] are stacked
   with the leaf prior's square root and triangularised (Householder QR) on the leaf's columns.
   The top rows are the leaf's conditional given the other slots (its belief is recovered from it
   at the end: ``b(leaf, rest) = p(leaf | rest) b(rest)``); the rows below are the factor on the
   remaining slots. Dynamics (x, u, x) becomes a pairwise factor on (x_k, x_{k+1}); the tracking
   and measurement factors become priors on x_k. No precision is subtracted from another: a stiff
   factor (sigma_dynamics = 1e-6, precision 1e12) next to a unit one keeps every digit.

What is left is, for every robot, a chain in time (:mod:`.chains`), plus cross factors. The one
mutation is :meth:`ReducedGraph.set_prior` (the closed loop's carried-over prior); :meth:`refresh`
re-reads numbers the graph changed in place, :meth:`relinearise_at` moves the nonlinear factors.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph, linearised_rows, whitened_rows
from unigbp_bench.solvers.chain import conditional_means, psd_sqrt_batch, triangularise_batch
from unigbp_bench.solvers.gbp.batches import AbsorbedFactor, MessageBatch
from unigbp_bench.solvers.gbp.divergence import GBPDivergence
from unigbp_bench.solvers.linalg import add_normal_equations, c_order, gershgorin_bound
from unigbp_bench.spec import MAX_PRECISION


def same(a: np.ndarray, b: np.ndarray) -> bool:
    """Whether two arrays hold the same numbers in the same shape (``np.array_equal`` without its
    conversions: the set-up compares a few small arrays at every control step)."""
    return a is b or (a.shape == b.shape and bool((a == b).all()))


def same_rows(rows: tuple, eb: MessageBatch) -> bool:
    """Whether rows (A, c, live) (:meth:`ReducedGraph.rows_at`) are exactly batch ``eb``'s."""
    (A, c, live), (A0, c0, live0) = rows, eb.rows
    if (live is None) != (live0 is None):  # one compact, one not: every factor's rows compared
        full = MessageBatch(eb.index, eb.ids, eb.slots, eb.linear, eb.dims, eb.real, eb.perms, eb.others, eb.offs)
        full.set_rows(A, c, live)
        return same(full.A, eb.A) and same(full.c, eb.c)
    return (live is None or same(live, live0)) and same(A, A0) and same(c, c0)


class ReducedGraph:
    """A graph with its unary factors folded and its leaves absorbed (see the module docstring).

    Parameters
    ----------
    graph : Graph

    Attributes
    ----------
    batches : list of MessageBatch
        The factors that pass messages, in graph order; their message rows are 0 .. ``n_slots``.
    absorbed : list of AbsorbedFactor
    prior_lam, prior_eta : ndarray, shapes (V, Dv, Dv), (V, Dv)
        The constant priors: unary factors plus the absorbed factors that became unary.
    active : ndarray of bool, shape (V, Dv)
        The coordinates the messages determine (real, not a leaf's).
    """

    def __init__(self, graph: Graph):
        self.graph = graph
        self.nonlinear = any(not b.template.linear for b in graph.batches)
        self.check_precisions()
        V = graph.n_variables
        self.vrobot, self.vstep, self.vdim = graph.arrays
        self.Dv = Dv = int(self.vdim.max()) if V else 1
        self.offsets = graph.offsets
        self.real = np.arange(Dv)[None, :] < self.vdim[:, None]  # (V, Dv)
        self.padding = (~self.real).astype(float)  # the padding coordinates' unit precision
        self.unary_eta = np.zeros((V, Dv))
        self.unary_lam = np.zeros((V, Dv, Dv))
        self.unary_inputs = {}  # graph batch position -> its W, ids and the kernel's inputs (see fold_unary)
        self.fold_unary()  # unary linear factors: a constant prior per variable (set_prior may replace it)
        self.row_listeners = []  # chain systems holding copies of the chain batches' rows (see set_rows)
        self.last_rows = None  # (padded point, its nonlinear rows): see rows_at
        self.identities = {}  # (F, d) -> F identities d x d (see _add_prior_rows)
        # the multi-variable linear batches (their rows are kept) -> a copy of their numbers (see refresh)
        self.numbers = {}
        self.rows_of = {bi for bi, b in enumerate(graph.batches) if b.template.linear and b.template.arity > 1}
        for bi in self.rows_of:
            self._numbers_changed(bi)
        x0 = graph.init
        multi = [bi for bi, b in enumerate(graph.batches) if not (b.template.arity == 1 and b.template.linear)]
        uses = np.bincount(np.concatenate([graph.batches[bi].var_ids.ravel() for bi in multi] or [[]]).astype(np.int64),
                           minlength=V)
        self.is_leaf = np.zeros(V, dtype=bool)
        self.absorbed: list[AbsorbedFactor] = []
        self.batches: list[MessageBatch] = []
        n_slots = 0
        for bi in multi:
            b = graph.batches[bi]
            t = b.template
            leaf = next((j for j in range(t.arity) if np.all(uses[b.var_ids[:, j]] == 1)), None) if t.linear else None
            ab = None
            if leaf is not None:
                A, c = whitened_rows(graph, b, x0)
                keep = [j for j in range(t.arity) if j != leaf]
                offs = np.concatenate([[0], np.cumsum(t.dims)])
                cols = np.concatenate([np.arange(offs[j], offs[j + 1]) for j in [leaf, *keep]])
                keep_offs = np.concatenate([[0], np.cumsum([t.dims[j] for j in keep])]).astype(np.int64)
                ab = AbsorbedFactor(bi, leaf, keep, A, c, t.dims[leaf], b.var_ids[:, leaf], b.var_ids[:, keep], cols,
                                    keep_offs)
                self.is_leaf[b.var_ids[:, leaf]] = True
                self.absorbed.append(ab)
                if len(ab.keep) == 1:
                    continue
                ids, dims = b.var_ids[:, ab.keep], tuple(t.dims[j] for j in ab.keep)
            else:
                ids, dims = b.var_ids, t.dims
            eb = MessageBatch.new(bi, ids, dims, t.linear, n_slots, Dv)
            n_slots += eb.slots.size
            if ab is not None:
                ab.batch = eb
            elif t.linear:
                eb.set_rows(*whitened_rows(graph, b, x0))
            self.batches.append(eb)
        self.n_slots = n_slots
        self.active = self.real & ~self.is_leaf[:, None]  # coordinates the messages determine
        self.prior_lam, self.prior_eta = self.unary_lam.copy(), self.unary_eta.copy()
        if self.nonlinear:  # linearised at the initial values (a template's compiled rows where it has them)
            self.relinearise_at(self.padded(x0))
        self.absorb_leaves()

    # --- set-up -------------------------------------------------------------------------------
    def check_precisions(self, batches=None):
        """Refuse a factor precision beyond ``MAX_PRECISION`` (checked once per shared matrix), of every
        batch or of the graph batches at positions ``batches``."""
        for b in self.graph.batches if batches is None else [self.graph.batches[bi] for bi in batches]:
            W = b.W[:1] if b.W.strides[0] == 0 else b.W  # one matrix broadcast to the batch: check it once
            bound = gershgorin_bound(W) if len(b) else 0.0  # >= the largest eigenvalue
            stiff = float(np.max(np.linalg.eigvalsh(W))) if bound > MAX_PRECISION else bound
            if stiff > MAX_PRECISION * (1 + 1e-9):
                raise GBPDivergence(0, f"factor '{b.name}' has precision {stiff:.3g} > {MAX_PRECISION:g}, beyond the "
                                    "range float64 message passing is checked for",
                                    "sigmas >= 1e-6; exact constraints belong to GTSAM (--hard-dynamics)")

    def fold_unary(self):
        """The unary linear factors in canonical form, J^T W J and J^T W b per variable (no rows needed);
        the padding coordinates get a unit precision."""
        Dv = self.Dv
        self.unary_eta[:] = 0.0
        self.unary_lam[:] = 0.0
        self.unary_lam[:, np.arange(Dv), np.arange(Dv)] = self.padding
        x0 = self.graph.init
        for bi, b in enumerate(self.graph.batches):
            t = b.template
            if t.arity == 1 and t.linear:
                J, rhs = linearised_rows(self.graph, b, x0)
                # the kernel's C-contiguous ids, W and (a constant template's) J, kept while the batch keeps
                # its W and ids (a W that can be written to in place is copied again every time)
                kept = self.unary_inputs.get(bi)
                if kept is None or kept[0] is not b.W or b.W.flags.writeable or kept[1] is not b.var_ids:
                    kept = self.unary_inputs[bi] = (b.W, b.var_ids, *c_order(b.var_ids[:, 0], b.W, J))
                J = kept[4] if isinstance(t, fac.LinearTemplate) else np.ascontiguousarray(J)
                add_normal_equations(self.unary_lam, self.unary_eta, kept[2], J, kept[3], *c_order(rhs))

    def absorb_leaves(self):
        """Absorb every leaf into its factor (square-root form, with the leaf's current prior) and
        rebuild the priors: unary factors plus the absorbed factors that became unary."""
        self.prior_lam, self.prior_eta = self.unary_lam.copy(), self.unary_eta.copy()
        for ab in self.absorbed:
            cols, dl = ab.cols, ab.dl
            F, d = ab.c.shape
            na = cols.size
            lam = np.ascontiguousarray(self.unary_lam[ab.leaf_ids, :dl, :dl])
            eta = np.ascontiguousarray(self.unary_eta[ab.leaf_ids, :dl])
            inputs = (ab.A, ab.c, lam, eta)
            if ab.absorbed_from is not None and all(same(a, b)
                                                    for a, b in zip(ab.absorbed_from, inputs, strict=True)):
                # the same rows and leaf prior as last time (a receding window's dynamics): the same result
                if ab.batch is None:
                    self._add_prior_rows(ab.prior_ids, *ab.rows)
                continue
            sq = psd_sqrt_batch(lam, eta)
            rhs = np.concatenate([ab.c, sq[:, :, dl]], axis=1)  # (F, d + dl)
            if ab.A.strides[0] == 0 and np.all(lam == lam[:1]):
                # one Jacobian and one leaf precision for the whole batch: triangularise [A | I] once
                # (and again only when either changes), its identity block becomes Q^T, and every
                # factor's right-hand side is Q^T r
                if ab.shared is None or ab.shared[0] is not ab.A or not same(ab.shared[1], lam[0]):
                    M = np.zeros((1, d + dl, na + d + dl))
                    M[0, :d, :na] = ab.A[0][:, cols]
                    M[0, d:, :dl] = sq[0, :, :dl]
                    M[0, :, na:] = np.eye(d + dl)
                    triangularise_batch(M, dl)
                    R_top, R_red = M[0, :dl, :na], M[0, dl:, dl:na]
                    R_red = np.broadcast_to(R_red, (F, *R_red.shape))
                    if ab.batch is None:  # rows added to the priors at every call: C-contiguous once
                        R_red = np.ascontiguousarray(R_red)
                    ab.shared = (ab.A, lam[0].copy(), M[0, :, na:].T, np.broadcast_to(R_top, (F, *R_top.shape)), R_red)
                _, _, Qt, ab.cond_R, A = ab.shared
                t = rhs @ Qt
                ab.cond_d, c = t[:, :dl], t[:, dl:]
            else:
                M = np.zeros((F, d + dl, na + 1))
                M[:, :d, :na] = ab.A[:, :, cols]
                M[:, d:, :dl] = sq[:, :, :dl]
                M[:, :, -1] = rhs
                triangularise_batch(M, dl)
                ab.cond_R, ab.cond_d = M[:, :dl, :-1].copy(), M[:, :dl, -1].copy()
                A, c = np.ascontiguousarray(M[:, dl:, dl:-1]), np.ascontiguousarray(M[:, dl:, -1])
            ab.rows, ab.absorbed_from = (A, c), inputs
            if ab.batch is None:
                self._add_prior_rows(ab.prior_ids, A, c)
            else:
                self.set_rows(ab.batch, A, c)

    def _add_prior_rows(self, ids: np.ndarray, A: np.ndarray, c: np.ndarray):
        """Add whitened unary rows A (F, d, D), c (F, d) on variables ``ids`` (F,) to the priors."""
        F, d = c.shape
        if (F, d) not in self.identities:  # rows already whitened: W = I, kept C-contiguous for the kernel
            self.identities[F, d] = np.ascontiguousarray(np.broadcast_to(np.eye(d), (F, d, d)))
        add_normal_equations(self.prior_lam, self.prior_eta, *c_order(ids, A), self.identities[F, d], *c_order(c))

    def set_rows(self, eb: MessageBatch, A: np.ndarray, c: np.ndarray, live: np.ndarray | None = None):
        """Give a batch new whitened rows (see :meth:`MessageBatch.set_rows`); the chain systems holding a
        chain batch's rows copy them."""
        eb.set_rows(A, c, live)
        if eb.chain:
            for ch in self.row_listeners:
                ch.place_rows(eb)

    # --- changing the numbers -----------------------------------------------------------------
    def set_prior(self, *priors):
        """Replace the constant prior (the sum of unary linear factors) of some variables, given as
        ``vids, lam, eta`` triples: ``lam`` (len(vids), d, d) and ``eta`` (len(vids), d) in canonical form,
        d the dimension of ``vids`` (one per triple); the leaves are absorbed again once."""
        for vids, lam, eta in zip(priors[::3], priors[1::3], priors[2::3], strict=True):
            vids = np.atleast_1d(np.asarray(vids, dtype=np.int64))
            d = int(self.vdim[vids[0]])
            self.unary_lam[vids, :d, :d] = lam
            self.unary_eta[vids, :d] = eta
        self.absorb_leaves()

    def refresh(self, lin_point: np.ndarray):
        """Re-read every factor's precision and parameters from the graph (same variables and factors,
        numbers changed in place): unary factors folded again, leaves re-absorbed, the other linear
        factors' rows rebuilt where their numbers changed (a receding window's dynamics, measurement and
        tracking factors keep theirs: only their leaves' priors move), the nonlinear ones relinearised at
        ``lin_point`` (padded)."""
        changed = [bi for bi in range(len(self.graph.batches)) if bi not in self.rows_of or self._numbers_changed(bi)]
        self.check_precisions(changed)
        self.fold_unary()
        self.last_rows = None  # the factors' numbers changed: rows kept for a point are stale
        g, x0 = self.graph, self.graph.init
        for ab in self.absorbed:
            if ab.index in changed:
                ab.A, ab.c = whitened_rows(g, g.batches[ab.index], x0)
        absorbed = {id(ab.batch) for ab in self.absorbed if ab.batch is not None}
        for eb in self.batches:
            if eb.linear and id(eb) not in absorbed and eb.index in changed:
                self.set_rows(eb, *whitened_rows(g, g.batches[eb.index], x0))
        if self.nonlinear:
            self.relinearise_at(lin_point)
        self.absorb_leaves()

    def _numbers_changed(self, bi: int) -> bool:
        """Whether graph batch ``bi``'s precisions or parameters differ from those it had at the last
        call (always True the first time); keeps a copy of them. Unary and nonlinear batches are read
        again at every refresh (folded, relinearised) and are not asked about."""
        b = self.graph.batches[bi]
        W = b.W[:1] if b.W.strides[0] == 0 else b.W  # one matrix broadcast to the batch
        now = (W, *(np.asarray(b.params[k]) for k in sorted(b.params)))
        seen = self.numbers.get(bi)
        if seen is not None and len(seen) == len(now) and all(
                same(a, c) for a, c in zip(seen, now, strict=True)):
            return False
        self.numbers[bi] = tuple(np.array(a) for a in now)
        return True

    def relinearise_at(self, point: np.ndarray):
        """The nonlinear factors' rows linearised at padded values ``point`` (V, Dv)."""
        for eb, rows in zip(self.nonlinear_batches(), self.rows_at(point), strict=True):
            self.set_rows(eb, *rows)

    def same_rows_at(self, point: np.ndarray) -> bool:
        """Whether the nonlinear factors linearised at padded values ``point`` give exactly the rows they
        have now (a hinge inactive at both points: zero rows), i.e. the same linear model. Where every
        factor is silent now and has no residual at ``point`` (:meth:`silent_at`), no row is computed."""
        batches = self.nonlinear_batches()
        if all(self.silent_at(eb, point) for eb in batches):
            return True
        return all(same_rows(rows, eb) for eb, rows in zip(batches, self.rows_at(point), strict=True))

    def silent_at(self, eb: MessageBatch, point: np.ndarray) -> bool:
        """Whether every factor of nonlinear batch ``eb`` has zero rows now and zero rows at padded values
        ``point``: a template whose factors without a residual have no Jacobian (``silent_where_zero``),
        with no residual at ``point``."""
        b = self.graph.batches[eb.index]
        if not (b.template.silent_where_zero and eb.silent().all() and not np.any(eb.live_rows()[1])):
            return False
        return not np.any(b.template.residual(eb.split(eb.slot_values(point)), b.params))

    def nonlinear_batches(self) -> list:
        return [eb for eb in self.batches if not eb.linear]

    def rows_at(self, point: np.ndarray) -> list:
        """The nonlinear batches' whitened rows ``[(A, c, live), ...]`` at padded values ``point`` (as
        :meth:`MessageBatch.set_rows` takes them: ``live`` None, every factor's; else compact); the last
        point's are kept, so that the verdict's check and the next relinearisation at the same point
        (Gauss-Newton's full step) evaluate them once."""
        if self.last_rows is not None and same(self.last_rows[0], point):
            return self.last_rows[1]
        flat, rows = None, []
        for eb in self.nonlinear_batches():
            b = self.graph.batches[eb.index]
            # a template's compiled path on the padded values (one precision for the batch), else the generic one
            AC = b.template.rows_in_place(point, eb.ids, b.W[0], b.params) if b.W.strides[0] == 0 else None
            if AC is None:
                flat = self.flat(point) if flat is None else flat
                AC = (*whitened_rows(self.graph, b, flat), None)
            rows.append(AC)
        self.last_rows = (point.copy(), rows)
        return rows

    # --- values ---------------------------------------------------------------------------------
    def padded(self, flat: np.ndarray) -> np.ndarray:
        """Stacked values (total_dim,) as padded per-variable values (V, Dv), zero in the padding."""
        out = np.zeros((self.graph.n_variables, self.Dv))
        cols = self.offsets[:-1, None] + np.arange(self.Dv)
        out[self.real] = flat[cols[self.real]]
        return out

    def flat(self, padded: np.ndarray) -> np.ndarray:
        """Padded values (V, Dv) as the stacked vector (total_dim,)."""
        return padded[self.real]

    def recover_leaf_means(self, means: np.ndarray):
        """Write every leaf's mean into ``means`` (V, Dv) from its conditional R_ll leaf + H rest ~ d:
        R_ll^-1 (d - H mu_rest)."""
        for ab in self.absorbed:
            conditional_means(*c_order(ab.cond_R, ab.cond_d, ab.keep_ids, ab.keep_offs), means, ab.leaf_ids)
