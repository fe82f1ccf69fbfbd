"""Batched symmetric eliminations for Gaussian messages in canonical form (eta, Lambda).

Everything here is vectorised over a leading batch dimension F and loops only over the (tiny)
matrix dimension. Pivots are tested *relative to their own diagonal entry* before elimination:
a pivot below ``rtol`` times it is a direction the batch element knows nothing about (e.g. a
variable that has received no message yet). Such a pivot is treated as exactly zero, which is the
limit of a vanishing prior: for a PSD matrix a zero pivot's column is zero too, so the Schur
complement is the one of the pseudo-inverse and the message carries no information along that
direction instead of a roundoff-sized garbage one.
"""

from __future__ import annotations

import numpy as np

#: Relative pivot tolerance. Precisions from 1e-4 to 1e12 are fine; a pivot 1e-12 of its own
#: diagonal is indistinguishable from roundoff in float64 anyway.
RTOL = 1e-12


def eliminate(M: np.ndarray, h: np.ndarray, n_elim: int, rtol: float = RTOL):
    """Marginalise the first ``n_elim`` coordinates of canonical Gaussians.

    Parameters
    ----------
    M : ndarray, shape (F, D, D)
        Precisions (symmetric PSD).
    h : ndarray, shape (F, D)
        Information vectors.
    n_elim : int
        How many leading coordinates to eliminate.

    Returns
    -------
    S : ndarray, shape (F, D - n_elim, D - n_elim)
        The Schur complement M_kk - M_ke M_ee^+ M_ek (symmetrised).
    s : ndarray, shape (F, D - n_elim)
        h_k - M_ke M_ee^+ h_e.
    """
    F, D, _ = M.shape
    A = np.empty((F, D, D + 1))  # [M | h]: one rank-1 update per pivot updates both
    A[:, :, :D] = M
    A[:, :, D] = h
    thresh = rtol * np.diagonal(M, axis1=1, axis2=2)[:, :n_elim]
    inv = np.zeros(F)
    for p in range(n_elim):
        piv = A[:, p, p]
        ok = piv > thresh[:, p]
        inv.fill(0.0)
        np.divide(1.0, piv, out=inv, where=ok)
        col = A[:, p + 1:, p] * inv[:, None]
        A[:, p + 1:, p + 1:] -= col[:, :, None] * A[:, None, p, p + 1:]
    S = A[:, n_elim:, n_elim:D]
    return 0.5 * (S + np.swapaxes(S, 1, 2)), A[:, n_elim:, D]


def psd_solve(M: np.ndarray, h: np.ndarray, rtol: float = RTOL):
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
    M = np.array(M, dtype=np.float64, copy=True)
    h = np.array(h, dtype=np.float64, copy=True)
    F, D = h.shape
    diag0 = np.diagonal(M, axis1=1, axis2=2).copy()
    scale = np.abs(diag0)
    L = np.zeros((F, D, D))
    dinv = np.zeros((F, D))
    informed = np.ones(F, dtype=bool)
    indefinite = np.zeros(F, dtype=bool)
    for p in range(D):
        piv = M[:, p, p]
        ok = piv > rtol * scale[:, p]
        informed &= ok
        indefinite |= piv < -rtol * scale[:, p]
        inv = np.where(ok, 1.0 / np.where(ok, piv, 1.0), 0.0)
        dinv[:, p] = inv
        col = M[:, p + 1:, p] * inv[:, None]
        L[:, p + 1:, p] = col
        M[:, p + 1:, p + 1:] -= col[:, :, None] * M[:, None, p, p + 1:]
        h[:, p + 1:] -= col * h[:, p, None]
    x = np.zeros((F, D))
    for p in range(D - 1, -1, -1):
        x[:, p] = h[:, p] * dinv[:, p] - np.einsum("fq,fq->f", L[:, p + 1:, p], x[:, p + 1:])
    return x, informed, indefinite


def add_at(target: np.ndarray, ids: np.ndarray, values: np.ndarray) -> None:
    """``target[ids] += values`` with repeated ids summed (the batched ``np.add.at``), in place.

    Ids that are all distinct (one factor per variable in a batch, the usual case) are one fancy
    assignment; otherwise one ``np.bincount`` per matrix entry (the loop is over the tiny trailing
    dimensions, never over factors).
    """
    ids = np.asarray(ids, dtype=np.int64).ravel()
    if ids.size == 0:
        return
    counts = np.bincount(ids, minlength=target.shape[0])
    if counts.max() <= 1:
        target[ids] += values
        return
    flat = np.asarray(values, dtype=np.float64).reshape(ids.size, -1)
    out = np.empty((target.shape[0], flat.shape[1]))
    for j in range(flat.shape[1]):
        out[:, j] = np.bincount(ids, weights=flat[:, j], minlength=target.shape[0])
    target += out.reshape(target.shape)
