"""The state GBP iterates: factor-to-variable messages, beliefs, means and the linearisation point."""

from __future__ import annotations

import numpy as np

from unigbp_bench.solvers.gbp.batches import MessageBatch
from unigbp_bench.solvers.gbp.reduced import ReducedGraph
from unigbp_bench.solvers.linalg import PRECISION_RTOL, psd_solve, sum_messages


class MessageState:
    """Messages and beliefs on a reduced graph, in canonical form, padded to Dv per variable.

    Attributes
    ----------
    msg_eta, msg_lam : ndarray, shapes (S, Dv), (S, Dv, Dv)
        The latest factor-to-variable message of every slot (rows: ``MessageBatch.slots``).
    bel_eta, bel_lam : ndarray, shapes (V, Dv), (V, Dv, Dv)
        Beliefs: priors plus incoming messages.
    means : ndarray, shape (V, Dv)
    lin_point : ndarray, shape (V, Dv)
        Where the nonlinear factors are linearised.
    informed : ndarray of bool, shape (V,)
        The last chain pass determined the variable.
    sent : bool
        Some message has been sent (before that, beliefs are the priors).
    holders : dict
        Per batch index, (F,) bool: the factors of a batch with silent factors (a team's hinges) that hold
        a nonzero message in their own slots, while known (see :meth:`holding`). Whoever writes the message
        arrays other than through :meth:`update` calls :meth:`messages_written`.
    """

    def __init__(self, reduced: ReducedGraph):
        self.reduced = reduced
        S, Dv, V = reduced.n_slots, reduced.Dv, reduced.graph.n_variables
        self.sent = False
        self.msg_eta = np.zeros((S, Dv))
        self.msg_lam = np.zeros((S, Dv, Dv))
        self.means = reduced.padded(reduced.graph.init)
        self.lin_point = self.means.copy()
        self.informed = np.zeros(V, dtype=bool)
        self.bel_lam, self.bel_eta = reduced.prior_lam.copy(), reduced.prior_eta.copy()
        self.holders: dict[int, np.ndarray] = {}

    def messages_written(self):
        """The message arrays were written other than by :meth:`update` (a shift, a warm start, a lossy
        network): what :meth:`holding` knows is forgotten."""
        self.holders.clear()

    def holding(self, eb: MessageBatch) -> np.ndarray:
        """(F,) bool: the factors of ``eb`` with a nonzero message in their own slots (scanned once after the
        arrays were written, then kept by :meth:`update`)."""
        held = self.holders.get(eb.index)
        if held is None:
            held = self.holders[eb.index] = eb.heard(self.msg_lam, self.msg_eta, eb.slots)
        return held

    def sending(self, eb: MessageBatch) -> np.ndarray | slice:
        """The factors whose messages a send can change (:meth:`MessageBatch.sending`), from what
        :meth:`holding` knows."""
        return eb.sending(self.msg_lam, self.msg_eta, heard=self.holding(eb) if eb.sparse() else None)

    def slot_variables(self, cross_only: bool = False) -> tuple[np.ndarray, np.ndarray]:
        """The message slots a belief sums (every factor's, or the cross factors'), ascending, and the
        variable of each: of a sparse batch (:meth:`MessageBatch.sparse`), those of the factors holding a
        message."""
        slots, var = [], []
        for eb in self.reduced.batches:  # the batches' slot ranges are consecutive, in this order
            if cross_only and eb.chain:
                continue
            if eb.sparse():
                held = np.flatnonzero(self.holding(eb))
                slots.append(eb.slots[held].ravel())
                var.append(eb.ids[held].ravel())
            else:
                slots.append(eb.slots.ravel())
                var.append(eb.ids.ravel())
        if not slots:
            return np.zeros(0, dtype=np.int64), np.zeros(0, dtype=np.int64)
        return np.ascontiguousarray(np.concatenate(slots)), np.ascontiguousarray(np.concatenate(var))

    def refresh_beliefs(self, cross_only: bool = False):
        """Beliefs = priors + the incoming messages (of every factor, or of the cross factors only), each
        belief's messages summed in slot order (compiled; a zero message, a hinge out of contact, skipped:
        of a sparse batch only the factors holding one are read)."""
        r = self.reduced
        if not self.sent:
            self.bel_lam, self.bel_eta = r.prior_lam.copy(), r.prior_eta.copy()
            return
        slots, var = self.slot_variables(cross_only)
        lam, eta = np.zeros_like(r.prior_lam), np.zeros_like(r.prior_eta)
        sum_messages(slots, var, self.msg_lam, self.msg_eta, lam, eta)
        self.bel_lam, self.bel_eta = r.prior_lam + lam, r.prior_eta + eta

    def update(self, eb: MessageBatch, damping: float, sel=slice(None)):
        """New damped messages of the factors ``sel`` of a batch to all their slots (default: those that
        can change, :meth:`sending`); :meth:`holding` follows them."""
        if isinstance(sel, slice) and sel == slice(None):
            sel = self.sending(eb)
        eb.send(self.bel_lam, self.bel_eta, self.msg_lam, self.msg_eta, damping, sel=sel)
        self.sent = True
        held = self.holders.get(eb.index)
        if held is not None:
            if isinstance(sel, slice):
                del self.holders[eb.index]
            else:
                held[sel] = eb.heard(self.msg_lam, self.msg_eta, eb.slots[sel])

    def belief_means(self):
        """(means (V, Dv), informed (V,), indefinite (V,)) of the current beliefs."""
        mu, informed, indefinite = psd_solve(self.bel_lam, self.bel_eta, PRECISION_RTOL)
        # keep the last point where unknown; leaves are recovered from their factor
        mu = np.where((informed & ~self.reduced.is_leaf)[:, None], mu, self.means)
        return mu, informed, indefinite
