"""Message-passing factor batches, in the layout the compiled kernels read.

A :class:`MessageBatch` is one factor batch of the graph (two or more slots, once a leaf is absorbed)
with its message rows in the global message arrays; an :class:`AbsorbedFactor` is a linear factor
that absorbed its leaf variable (see :mod:`.reduced`).
"""

from __future__ import annotations

import functools
from dataclasses import dataclass

import numpy as np

from unigbp_bench.solvers.linalg import PRECISION_RTOL, c_order, factor_messages, nonzero_rows


@functools.lru_cache(maxsize=64)
def slot_layout(dims: tuple, Dv: int):
    """A batch's layout from its slot dimensions (a pure function of them, so computed once each).

    ``real``: the padded joint coordinates (Dv per slot) of the real ones; ``perms``: per target
    slot j, the padded coordinates with the other slots first and j last; ``others``: the other
    slots of each slot; ``offs``: slot p's columns in the real coordinates, offs[p] .. offs[p + 1].
    """
    k = len(dims)
    real = np.concatenate([j * Dv + np.arange(d) for j, d in enumerate(dims)])
    others = np.array([[o for o in range(k) if o != j] for j in range(k)], dtype=np.int64).reshape(k, k - 1)
    perms = np.array([np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in [*others[j], j]]) for j in range(k)])
    offs = np.concatenate([[0], np.cumsum(dims)]).astype(np.int64)
    for a in (real, perms, others, offs):
        a.flags.writeable = False
    return real, perms, others, offs


@dataclass
class MessageBatch:
    """One message-passing factor batch (two or more slots once its leaf is absorbed).

    ``A``, ``c``: whitened rows at the current linearisation, (F, d, D_real) and (F, d); :meth:`joint` is
    ``L = A^T A``, ``e = A^T c``, the joint in canonical form. A nonlinear batch whose factors are mostly
    silent (a team's hinges, most out of contact) keeps only the rows of the factors ``live`` that say
    something (:meth:`set_rows` with ``live``); ``A`` and ``c`` are then made from them when asked for.
    For flooding, :meth:`padded` is the joint padded to Dv per slot, (F, D, D) (one matrix broadcast when
    the batch shares it) and (F, D); ``perms[j]`` orders its coordinates with the other slots first
    (``others[j]``) and j last, and eliminating the first (k - 1) Dv of them gives the message to j.
    """

    index: int  # position in graph.batches
    ids: np.ndarray  # (F, k)
    slots: np.ndarray  # (F, k) rows in the global message arrays
    linear: bool
    dims: tuple
    real: np.ndarray  # (D_real,) padded joint coordinates of the real ones
    perms: np.ndarray  # (k, D)
    others: np.ndarray  # (k, k - 1)
    offs: np.ndarray  # (k + 1,) slot p's columns in the real coordinates: offs[p] .. offs[p + 1]
    chain: bool = False  # a pairwise factor between consecutive nodes of a robot's chain
    rows: tuple = None  # (A, c, live): every factor's rows (live None), or those of the factors ``live`` alone
    full: tuple = None  # (A, c) of every factor, made from compact rows when asked for
    L: np.ndarray = None
    e: np.ndarray = None
    Lp: np.ndarray = None
    ep: np.ndarray = None
    quiet: np.ndarray = None  # (F,) see silent()
    slot_range: slice | None = None  # ``slots`` as one slice of the message arrays (consecutive: see new())

    @classmethod
    def new(cls, index: int, ids: np.ndarray, dims: tuple, linear: bool, first_slot: int, Dv: int) -> MessageBatch:
        """A batch on variables ``ids`` (F, k) whose message rows start at ``first_slot``."""
        F, k = ids.shape
        slots = first_slot + np.arange(F * k).reshape(F, k)
        return cls(index, ids, slots, linear, dims, *slot_layout(dims, Dv),
                   slot_range=slice(first_slot, first_slot + F * k))

    def set_rows(self, A: np.ndarray, c: np.ndarray, live: np.ndarray | None = None):
        """Store whitened rows: of every factor, or (``live`` (n,), ascending) of those factors alone, the
        others' rows zero; the canonical and padded forms are made again when needed."""
        self.rows, self.full = (A, c, live), None
        self.L = self.e = self.Lp = self.ep = self.quiet = None

    @property
    def A(self) -> np.ndarray:
        """(F, d, D_real) every factor's whitened Jacobian rows."""
        return self._full()[0]

    @property
    def c(self) -> np.ndarray:
        """(F, d) every factor's right-hand side."""
        return self._full()[1]

    def _full(self) -> tuple:
        A, c, live = self.rows
        if live is None:
            return A, c
        if self.full is None:
            F = len(self.ids)
            fA, fc = np.zeros((F, *A.shape[1:])), np.zeros((F, *c.shape[1:]))
            fA[live], fc[live] = A, c
            self.full = fA, fc
        return self.full

    def live_rows(self) -> tuple:
        """(A, c, ids): the rows of the factors that may say something and their variables (every factor,
        or the ``live`` ones of compact rows)."""
        A, c, live = self.rows
        return (A, c, self.ids) if live is None else (A, c, self.ids[live])

    def rows_of(self, sel: np.ndarray) -> tuple:
        """(A, c) of the factors ``sel`` (an index array), from compact rows without making every factor's."""
        A, c, live = self.rows
        if live is None:
            return A[sel], c[sel]
        pos = np.minimum(np.searchsorted(live, sel), max(live.size - 1, 0))
        hit = np.flatnonzero(live[pos] == sel) if live.size else np.zeros(0, dtype=np.int64)
        As, cs = np.zeros((len(sel), *A.shape[1:])), np.zeros((len(sel), *c.shape[1:]))
        As[hit], cs[hit] = A[pos[hit]], c[pos[hit]]
        return As, cs

    def silent(self) -> np.ndarray:
        """(F,) bool: the factors whose rows are all zero (a hinge out of contact), which say nothing."""
        if self.quiet is None:
            A, _, live = self.rows
            if live is not None:
                self.quiet = np.ones(len(self.ids), dtype=bool)
                self.quiet[live] = False
            elif A.strides[0] == 0 and np.any(A[0]):
                self.quiet = np.zeros(len(A), dtype=bool)
            else:
                self.quiet = ~np.any(A.reshape(len(A), -1), axis=1)
        return self.quiet

    def joint(self):
        """The joint in canonical form, Lambda_f = A^T A and eta_f = A^T c (real coordinates); a
        broadcast view of one matrix when the batch shares its rows' Jacobian (stride 0)."""
        if self.L is None:
            A = self.rows[0]
            if self.rows[2] is None and A.strides[0] == 0:
                A0 = A[0]
                self.L, self.e = np.broadcast_to(A0.T @ A0, (len(A), A0.shape[1], A0.shape[1])), self.c @ A0
            else:  # only the factors that say something (einsum: twice a batched matmul's speed on (F, 1, D))
                F, D = len(self.ids), self.real.size
                live = np.flatnonzero(~self.silent())
                self.L, self.e = np.zeros((F, D, D)), np.zeros((F, D))
                self.L[live], self.e[live] = self._canonical(*self.rows_of(live))
        return self.L, self.e

    @staticmethod
    def _canonical(A: np.ndarray, c: np.ndarray) -> tuple:
        return np.einsum("fdi,fdj->fij", A, A), np.einsum("fdk,fd->fk", A, c)

    def padded(self, Dv: int, sel=slice(None)):
        """The joint padded to Dv per slot: (F, D, D) and (F, D), C-contiguous (what the message kernel
        takes: made once here, not at every send); of the factors ``sel`` alone (an index array) from their
        rows, where the batch does not share one Jacobian (a team's hinges: the few that send)."""
        if not (isinstance(sel, slice) or self.rows[0].strides[0] == 0):
            L, e = self._canonical(*self.rows_of(sel))
            return self._pad(L, e, Dv)
        if self.Lp is None:
            self.Lp, self.ep = self._pad(*self.joint(), Dv)
        return self.Lp[sel], self.ep[sel]

    def _pad(self, L: np.ndarray, e: np.ndarray, Dv: int) -> tuple:
        F, k = len(L), len(self.dims)
        D = k * Dv
        if self.real.size == D:  # no padding: the joint itself
            return c_order(L, e)
        shared = L.strides[0] == 0
        Lpad = np.zeros((1 if shared else F, D, D))
        Lpad[:, self.real[:, None], self.real[None, :]] = L[:1] if shared else L
        ep = np.zeros((F, D))
        ep[:, self.real] = e
        return (np.ascontiguousarray(np.broadcast_to(Lpad, (F, D, D))) if shared else Lpad), ep

    def send(self, bel_lam, bel_eta, msg_lam, msg_eta, damping: float, ids=None, slots=None, sel=slice(None)):
        """New damped messages of the factors ``sel`` to all their slots, written into ``msg_*``
        (compiled: :func:`~unigbp_bench.solvers.linalg.factor_messages`).

        ``ids`` and ``slots`` (F, k) say where each slot's belief and old message are read (default:
        the batch's own variables and message rows); a variable-to-factor message is belief minus
        old message.
        """
        ids = self.ids if ids is None else ids
        slots = self.slots if slots is None else slots
        if isinstance(sel, slice) and sel == slice(None):
            sel = self.sending(msg_lam, msg_eta, slots)
        Lp, ep = self.padded(bel_eta.shape[1], sel)
        factor_messages(*c_order(Lp, ep, self.perms, ids[sel], slots[sel], self.others), bel_lam, bel_eta,
                        msg_lam, msg_eta, float(damping), PRECISION_RTOL)

    def sparse(self) -> bool:
        """Whether some factor says nothing (a nonlinear batch with a hinge out of contact): then only the
        others and those still holding a message are sent (:meth:`sending`) and summed."""
        return not self.linear and bool(self.silent().any())

    def sending(self, msg_lam: np.ndarray, msg_eta: np.ndarray, slots: np.ndarray | None = None,
                heard: np.ndarray | None = None):
        """The factors whose messages a send can change, as an index for ``send(sel=...)``: every one
        (``slice(None)``), or, in a :meth:`sparse` batch, the factors that say something and those still
        holding a message in ``slots`` (default: the batch's own rows; ``heard``, (F,) bool: that scan's
        answer where the caller knows it). A factor with zero rows and zero messages sends zero messages
        again, the kernel's own answer exactly, so it is left out (most hinges of a team are out of contact)."""
        if not self.sparse():
            return slice(None)
        if heard is None:
            heard = self.heard(msg_lam, msg_eta, self.slots if slots is None else slots)
        return np.flatnonzero(~self.silent() | heard)

    def heard(self, msg_lam: np.ndarray, msg_eta: np.ndarray, slots: np.ndarray) -> np.ndarray:
        """(len(slots),) bool: the factors with a nonzero message in some slot of their row of ``slots``
        (F', k); read in place (no gather) when those are the batch's own message rows."""
        F = len(slots)
        if slots is self.slots and self.slot_range is not None:
            lam, eta = msg_lam[self.slot_range], msg_eta[self.slot_range]
        else:
            lam, eta = msg_lam[slots], msg_eta[slots]
        if F == 0:
            return np.zeros(0, dtype=bool)
        return nonzero_rows(lam.reshape(F, -1), eta.reshape(F, -1))

    def split(self, values: np.ndarray) -> list:
        """The slots' values side by side (F, D_real), as :meth:`slot_values` gives them, as one array per slot
        (what a template's ``residual`` and ``jacobians`` take)."""
        return [values[:, self.offs[p]:self.offs[p + 1]] for p in range(len(self.dims))]

    def slot_values(self, padded: np.ndarray, rows: np.ndarray | None = None) -> np.ndarray:
        """The values of the slots side by side, (F, D_real), from padded per-variable values (V, Dv)
        (``np.take``: a tenth of fancy indexing's time on a team's hinges); of the factors ``rows`` alone
        when given."""
        ids = self.ids if rows is None else self.ids[rows]
        F, k = ids.shape
        values = np.take(padded, ids, axis=0).reshape(F, k * padded.shape[1])
        return values if self.real.size == values.shape[1] else values[:, self.real]


@dataclass
class AbsorbedFactor:
    """A linear factor that absorbed its leaf variable (see :mod:`.reduced`)."""

    index: int  # position in graph.batches
    leaf: int  # the leaf's slot
    keep: list  # the other slots
    A: np.ndarray  # (F, d, D_all) whitened rows in the batch's slot order (a broadcast view when shared)
    c: np.ndarray  # (F, d) their right-hand side
    dl: int  # the leaf's dimension
    leaf_ids: np.ndarray  # (F,)
    keep_ids: np.ndarray  # (F, k - 1)
    cols: np.ndarray  # the columns of A in the order leaf, then kept slots
    keep_offs: np.ndarray  # (k,) kept slot p's columns in H: keep_offs[p] .. keep_offs[p + 1]
    batch: MessageBatch | None = None  # the message-passing batch on the kept slots (None: it became a prior)
    cond_R: np.ndarray = None  # (F, d_leaf, d_leaf + D_keep): [R_ll | H] of the leaf's conditional
    cond_d: np.ndarray = None  # (F, d_leaf): its right-hand side d, R_ll leaf + H rest ~ d
    rows: tuple = None  # (A, c): the whitened rows left on the kept slots
    absorbed_from: tuple = None  # (A, c, leaf precision, leaf eta) that cond_* and rows were made from
    shared: tuple = None  # one Jacobian and one leaf precision: (A, lam, Q^T, R's rows) of its triangularisation
    prior_ids: np.ndarray = None  # (F,) the kept variable, C-contiguous, where there is one (a prior)

    def __post_init__(self):
        if self.keep_ids.shape[1] == 1:
            self.prior_ids = np.ascontiguousarray(self.keep_ids[:, 0])
