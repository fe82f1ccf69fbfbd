"""Batched kernels on factors in canonical form (eta, Lambda): flooding's messages, the gradient
of the energy (the convergence verdict), unary factors' normal equations, scatter-adds.

Everything here is batched over a leading dimension F and compiled (numba): the loops over the
batch and the tiny matrix dimension run in machine code, one implementation per kernel. Pivots are
tested *relative to their own diagonal entry* before elimination: a pivot below ``rtol`` times it is
a direction the batch element knows nothing about (e.g. a variable that has received no message
yet). Such a pivot is treated as exactly zero, which is the limit of a vanishing prior: for a PSD
matrix a zero pivot's column is zero too, so the Schur complement is the one of the pseudo-inverse
and the message carries no information along that direction instead of a roundoff-sized garbage one.
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Relative pivot tolerance of canonical forms (precision matrices Lambda): a pivot below
#: PRECISION_RTOL times its own diagonal entry is taken as no information. Precisions from 1e-4 to
#: 1e12 are fine; a pivot 1e-12 of its diagonal is indistinguishable from roundoff in float64.
#: (Square-root factors have their own, :data:`~unigbp_bench.solvers.chain.ROOT_RTOL`.)
PRECISION_RTOL = 1e-12


@njit(cache=True)
def _eliminate(A, n_elim, rtol, diag):
    """Marginalise the first ``n_elim`` coordinates of [M | h] = A (D, D + 1), in place.

    Afterwards A[n_elim:, n_elim:D] is the Schur complement M_kk - M_ke M_ee^+ M_ek (upper and
    lower parts both updated) and A[n_elim:, D] is h_k - M_ke M_ee^+ h_e. A pivot not above
    ``rtol`` times its original diagonal ``diag[p]`` is no information: skipped (pseudo-inverse).
    """
    D = A.shape[0]
    for p in range(n_elim):
        piv = A[p, p]
        if not piv > rtol * diag[p]:
            continue  # no information along this coordinate: its column is zero too (PSD)
        inv = 1.0 / piv
        for i in range(p + 1, D):
            c = A[i, p] * inv
            if c != 0.0:
                for j in range(p + 1, D + 1):
                    A[i, j] -= c * A[p, j]


@njit(cache=True)
def factor_messages(Lp, ep, perms, ids, slots, others, bel_lam, bel_eta, msg_lam, msg_eta, beta, rtol):
    """Every factor's new messages to each of its slots, damped, written into ``msg_lam``/``msg_eta``.

    For factor f and target slot j: its joint ``Lp[f]`` (D, D), ``ep[f]`` (D,), padded to Dv per
    slot, in the order ``perms[j]`` (the other slots first, j last), plus the variable-to-factor
    messages of the other slots o (belief minus the factor's last message to o) on their diagonal
    blocks; the first (k - 1) Dv coordinates marginalised out leave the message to j (symmetrised).
    A coordinate whose precision cancels to below ``rtol`` times its diagonal in the joint is no
    information (e.g. the dynamics' message into x_{k+1} before x_k has heard anything is 0 up to
    roundoff, which could be -1e-16): its row, column and eta entry are set to 0. All k messages of
    a factor are computed from its old ones before any is replaced, and new = (1 - beta) new +
    beta old. ``ids``, ``slots`` (F, k): variables and message rows; ``others``
    (k, k - 1); ``bel_*`` (V, Dv[, Dv]); ``msg_*`` (S, Dv[, Dv]).
    """
    F, D = ep.shape
    k = ids.shape[1]
    Dv = bel_eta.shape[1]
    n = (k - 1) * Dv
    A = np.empty((D, D + 1))
    diag = np.empty(D)
    new_lam = np.empty((k, Dv, Dv))
    new_eta = np.empty((k, Dv))
    for f in range(F):
        for j in range(k):
            for a in range(D):
                pa = perms[j, a]
                for b in range(D):
                    A[a, b] = Lp[f, pa, perms[j, b]]
                A[a, D] = ep[f, pa]
            for p in range(k - 1):
                v, sl = ids[f, others[j, p]], slots[f, others[j, p]]
                for a in range(Dv):
                    A[p * Dv + a, D] += bel_eta[v, a] - msg_eta[sl, a]
                    for b in range(Dv):
                        A[p * Dv + a, p * Dv + b] += bel_lam[v, a, b] - msg_lam[sl, a, b]
            for a in range(D):
                diag[a] = A[a, a]
            _eliminate(A, n, rtol, diag)
            for a in range(Dv):
                new_eta[j, a] = A[n + a, D]
                for b in range(Dv):
                    new_lam[j, a, b] = 0.5 * (A[n + a, n + b] + A[n + b, n + a])
            for a in range(Dv):  # what cancelled down to roundoff of the joint's own diagonal is no information
                if not new_lam[j, a, a] > rtol * diag[n + a]:
                    new_eta[j, a] = 0.0
                    for b in range(Dv):
                        new_lam[j, a, b] = 0.0
                        new_lam[j, b, a] = 0.0
        for j in range(k):
            sl = slots[f, j]
            for a in range(Dv):
                msg_eta[sl, a] = (1.0 - beta) * new_eta[j, a] + beta * msg_eta[sl, a]
                for b in range(Dv):
                    msg_lam[sl, a, b] = (1.0 - beta) * new_lam[j, a, b] + beta * msg_lam[sl, a, b]


def psd_solve(M: np.ndarray, h: np.ndarray, rtol: float = PRECISION_RTOL):
    """Solve M x = h for a batch of symmetric matrices by LDL^T with relative pivot tests.

    Parameters
    ----------
    M : ndarray, shape (F, D, D)
    h : ndarray, shape (F, D)

    Returns
    -------
    x : ndarray, shape (F, D)
        The solution; coordinates with a zero pivot (no information) get 0 in the LDL basis.
    informed : ndarray of bool, shape (F,)
        True where every pivot is positive (M is positive definite to working precision).
    indefinite : ndarray of bool, shape (F,)
        True where a pivot is negative beyond roundoff (M is not PSD: GBP has gone wrong).
    """
    return _psd_solve(np.ascontiguousarray(M, dtype=np.float64), np.ascontiguousarray(h, dtype=np.float64),
                      float(rtol))


@njit(cache=True)
def _psd_solve(M, h, rtol):
    F, D = h.shape
    x = np.zeros((F, D))
    informed = np.ones(F, dtype=np.bool_)
    indefinite = np.zeros(F, dtype=np.bool_)
    A = np.empty((D, D))
    b = np.empty(D)
    dinv = np.empty(D)
    for f in range(F):
        for i in range(D):  # element loops: numba compiles a slice assignment's checks for seconds
            for j in range(D):
                A[i, j] = M[f, i, j]
            b[i] = h[f, i]
        for p in range(D):
            piv = A[p, p]
            scale = abs(M[f, p, p])
            ok = piv > rtol * scale
            if not ok:
                informed[f] = False
            if piv < -rtol * scale:
                indefinite[f] = True
            dinv[p] = 1.0 / piv if ok else 0.0
            for i in range(p + 1, D):
                c = A[i, p] * dinv[p]
                A[i, p] = c  # L below the diagonal
                if c != 0.0:
                    for j in range(p + 1, D):
                        A[i, j] -= c * A[p, j]
                    b[i] -= c * b[p]
        for p in range(D - 1, -1, -1):
            acc = b[p] * dinv[p]
            for q in range(p + 1, D):
                acc -= A[q, p] * x[f, q]
            x[f, p] = acc
    return x, informed, indefinite


def c_order(*arrays: np.ndarray) -> list[np.ndarray]:
    """The arrays C-contiguous (views and broadcasts copied, the rest as they are): a kernel's inputs
    in one memory layout compile one signature, where numba compiles (for about a second each) one
    per combination of layouts it meets."""
    return [np.ascontiguousarray(a) for a in arrays]


def add_at(target: np.ndarray, ids: np.ndarray, values: np.ndarray) -> None:
    """``target[ids] += values`` with repeated ids summed (the batched ``np.add.at``), in place.

    ``target`` (V, ...) may be a view (e.g. the top-left d x d block of padded precisions) and
    ``values`` (F, ...) a broadcast; one compiled loop over the factors.
    """
    ids = np.asarray(ids, dtype=np.int64).ravel()
    if ids.size == 0:
        return
    values = np.broadcast_to(values, (ids.size, *target.shape[1:]))
    if target.ndim == 2:
        _add_rows2(target, ids, values)
    else:
        _add_rows3(target, ids, values)


def nonzero_rows(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(F,) bool: the rows of ``a`` (F, ...) or ``b`` (F, ...) with some nonzero entry; each row's scan
    stops at its first one (``np.any`` over a row reads all of it, and makes a temporary of bools)."""
    F = a.shape[0]
    return _nonzero_rows(*c_order(a.reshape(F, -1), b.reshape(F, -1)))


@njit(cache=True)
def _nonzero_rows(a, b):
    out = np.zeros(a.shape[0], dtype=np.bool_)
    for f in range(a.shape[0]):
        for i in range(a.shape[1]):
            if a[f, i] != 0.0:
                out[f] = True
                break
        if not out[f]:
            for i in range(b.shape[1]):
                if b[f, i] != 0.0:
                    out[f] = True
                    break
    return out


@njit(cache=True)
def sum_messages(slots, var, msg_lam, msg_eta, lam, eta):
    """``lam[var[t]] += msg_lam[slots[t]]`` and likewise ``eta``, t = 0, 1, ... in order, a message that is
    all zeros skipped (it adds nothing): the messages' sum per variable, in place."""
    D = msg_eta.shape[1]
    for t in range(slots.size):
        s = slots[t]
        nonzero = False
        for i in range(D):
            if msg_eta[s, i] != 0.0:
                nonzero = True
                break
        if not nonzero:
            for i in range(D):
                for j in range(D):
                    if msg_lam[s, i, j] != 0.0:
                        nonzero = True
                        break
                if nonzero:
                    break
        if nonzero:
            v = var[t]
            for i in range(D):
                eta[v, i] += msg_eta[s, i]
                for j in range(D):
                    lam[v, i, j] += msg_lam[s, i, j]


@njit(cache=True)
def _add_rows2(target, ids, values):
    for f in range(ids.size):
        for i in range(values.shape[1]):
            target[ids[f], i] += values[f, i]


@njit(cache=True)
def _add_rows3(target, ids, values):
    for f in range(ids.size):
        for i in range(values.shape[1]):
            for j in range(values.shape[2]):
                target[ids[f], i, j] += values[f, i, j]


@njit(cache=True)
def gershgorin_bound(W) -> float:
    """max over the batch and rows of sum_j |W[f, i, j]|: at least the largest eigenvalue of any W[f]."""
    out = 0.0
    for f in range(W.shape[0]):
        for i in range(W.shape[1]):
            acc = 0.0
            for j in range(W.shape[2]):
                acc += abs(W[f, i, j])
            out = max(out, acc)
    return out


@njit(cache=True)
def add_normal_equations(lam, eta, ids, J, W, rhs):
    """``lam[ids[f]] += J_f^T W_f J_f`` and ``eta[ids[f]] += J_f^T W_f rhs_f``, in place.

    A unary factor 0.5 |J v - rhs|_W^2 in canonical form, added to its variable's prior: ``J``
    (F, d, D), ``W`` (F, d, d), ``rhs`` (F, d); ``lam`` (V, Dv, Dv) and ``eta`` (V, Dv) padded
    (Dv >= D: the top-left D x D block is written).
    """
    F, d, D = J.shape
    WJ = np.empty((d, D))
    Wr = np.empty(d)
    for f in range(F):
        v = ids[f]
        for a in range(d):
            acc = 0.0
            for b in range(d):
                acc += W[f, a, b] * rhs[f, b]
            Wr[a] = acc
            for j in range(D):
                acc = 0.0
                for b in range(d):
                    acc += W[f, a, b] * J[f, b, j]
                WJ[a, j] = acc
        for i in range(D):
            acc = 0.0
            for a in range(d):
                acc += J[f, a, i] * Wr[a]
            eta[v, i] += acc
            for j in range(D):
                acc = 0.0
                for a in range(d):
                    acc += J[f, a, i] * WJ[a, j]
                lam[v, i, j] += acc


@njit(cache=True)
def prior_gradient(lam, eta, x, g, s):
    """The gradient of sum_v 0.5 x_v^T Lambda_v x_v - eta_v^T x_v and its size, written to g and s.

    ``g = Lambda x - eta`` and ``s = |Lambda| |x| + |eta|`` per variable (V, D), in place.
    """
    V, D = eta.shape
    for v in range(V):
        for i in range(D):
            gi = -eta[v, i]
            si = abs(eta[v, i])
            for j in range(D):
                gi += lam[v, i, j] * x[v, j]
                si += abs(lam[v, i, j]) * abs(x[v, j])
            g[v, i] = gi
            s[v, i] = si


@njit(cache=True)
def factor_gradient(A, c, ids, offs, x, g, s):
    """Add the gradient of sum_f 0.5 |A_f x_f - c_f|^2 and its size to g and s (V, Dv), in place.

    ``A`` (F, d, D) and ``c`` (F, d): whitened rows over the factor's slots side by side, slot p in
    columns offs[p] .. offs[p + 1] of variable ``ids[f, p]``. Per factor, r = A_f x_f - c_f; slot p
    receives its part of A_f^T r (the gradient) and of |A_f|^T (|A_f| |x_f| + |c_f|) (its size).
    """
    F, d, D = A.shape
    k = ids.shape[1]
    xf = np.empty(D)
    r = np.empty(d)
    size = np.empty(d)
    for f in range(F):
        for p in range(k):
            for j in range(offs[p], offs[p + 1]):
                xf[j] = x[ids[f, p], j - offs[p]]
        for i in range(d):
            ri = -c[f, i]
            si = abs(c[f, i])
            for j in range(D):
                ri += A[f, i, j] * xf[j]
                si += abs(A[f, i, j]) * abs(xf[j])
            r[i] = ri
            size[i] = si
        for p in range(k):
            v = ids[f, p]
            for j in range(offs[p], offs[p + 1]):
                gj = 0.0
                sj = 0.0
                for i in range(d):
                    gj += A[f, i, j] * r[i]
                    sj += abs(A[f, i, j]) * size[i]
                g[v, j - offs[p]] += gj
                s[v, j - offs[p]] += sj
