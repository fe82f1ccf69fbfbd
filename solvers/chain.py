"""Exact Gaussian BP along chains, in square-root information form (compiled with numba).

A *chain* is a sequence of variables z_0 .. z_T of one dimension n (one robot's states over a window,
or, in the ``cluster`` schedule, all robots' states of one step stacked). Its energy is

    sum_k 0.5 z_k^T Lambda_k z_k - eta_k^T z_k          (unary: priors and incoming messages)
  + sum_k 0.5 |F_k z_k + G_k z_{k+1} - c_k|^2            (pairwise, as whitened rows [F_k G_k | c_k])

BP on a chain is exact after one forward and one backward pass. Messages and beliefs are kept as
square-root information pairs (R, d), an n x n upper-triangular R with Lambda = R^T R and
eta = R^T d, and every elimination is a Householder QR of stacked rows, never a Schur complement of
precisions. A Schur complement of a stiff factor (sigma = 1e-6: precision 1e12) next to a unit one
subtracts two numbers of size 1e12 to get one of size 1 and loses twelve digits; QR of the whitened
rows (entries 1e6 and 1) loses none of them (the condition number is squared in information form,
not in square-root form). This is the square-root information smoother, written as BP:

* forward message into z_{k+1}: QR of [[R^f_k, 0 | d^f_k], [F_k, G_k | c_k]] eliminating z_k; what
  is left on z_{k+1}, combined with z_{k+1}'s unary, is R^f_{k+1} (the "filtered" belief);
* backward message into z_k: the same from the right, with R^c_{k+1} = unary (+) backward message;
* belief: QR of [[R^f_k | d^f_k], [R^b_k | d^b_k]]; means by back substitution.

The kernel is batched over chains (C, T + 1, n); the loop over chains and steps is compiled. numba
is a dependency because this loop is the engine's hot path: as NumPy it is a few dozen small calls
per step (measured 5-10x slower at 2 x 2000 steps; see README, "The GBP engine").
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Relative pivot tolerance: a diagonal entry of R below RTOL times its row's scale carries no
#: information (a direction no factor has reached); its coordinate is left undetermined.
RTOL = 1e-13


@njit(cache=True)
def _triangularise(M, r0, nrows, c0, c1):
    """Householder QR, in place, of rows r0 .. r0+nrows-1 on columns c0 .. c1-1 of M.

    Reflections are applied to every column >= c0 (the right-hand side is the last column). After
    it, row r0 + j holds the j-th row of the triangular factor, and the rows below the first
    (c1 - c0) hold zeros in columns c0 .. c1-1: what is left of them involves later columns only.
    """
    ncols = M.shape[1]
    rend = r0 + nrows
    for j in range(c1 - c0):
        col, row = c0 + j, r0 + j
        if row >= rend:
            break
        s = 0.0
        for i in range(row, rend):
            s += M[i, col] * M[i, col]
        if s == 0.0:
            continue
        x0 = M[row, col]
        nrm = np.sqrt(s)
        alpha = -nrm if x0 > 0 else nrm
        v0 = x0 - alpha
        vnorm2 = s - x0 * x0 + v0 * v0
        if vnorm2 == 0.0:
            continue
        for c in range(col + 1, ncols):
            dot = v0 * M[row, c]
            for i in range(row + 1, rend):
                dot += M[i, col] * M[i, c]
            f = 2.0 * dot / vnorm2
            M[row, c] -= f * v0
            for i in range(row + 1, rend):
                M[i, c] -= f * M[i, col]
        M[row, col] = alpha
        for i in range(row + 1, rend):
            M[i, col] = 0.0


@njit(cache=True)
def _psd_sqrt(lam, eta, out, r0):
    """Write a square-root form [R | d] of the PSD pair (lam, eta) into out[r0:r0+n], in place.

    Cholesky with a relative pivot test: a pivot below RTOL times its diagonal is a direction with
    no information and gives a zero row (the limit of a vanishing prior).
    """
    n = lam.shape[0]
    A = lam.copy()
    h = eta.copy()
    for p in range(n):
        for c in range(out.shape[1]):
            out[r0 + p, c] = 0.0
    for p in range(n):
        piv = A[p, p]
        if piv <= RTOL * max(lam[p, p], 1e-300):
            continue
        r = np.sqrt(piv)
        out[r0 + p, p] = r
        for c in range(p + 1, n):
            out[r0 + p, c] = A[p, c] / r
        out[r0 + p, n] = h[p] / r
        for a in range(p + 1, n):
            la = A[a, p] / piv
            h[a] -= la * h[p]
            for b in range(p + 1, n):
                A[a, b] -= la * A[p, b]


@njit(cache=True)
def _solve_upper(M, r0, n, out):
    """Back substitution R x = d with [R | d] = M[r0:r0+n, :n+1]; undetermined coordinates get 0.

    Returns True when every pivot carries information.
    """
    informed = True
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(M[r0 + i, i]))
    for i in range(n - 1, -1, -1):
        piv = M[r0 + i, i]
        if abs(piv) <= RTOL * scale or scale == 0.0:
            out[i] = 0.0
            informed = False
            continue
        acc = M[r0 + i, n]
        for c in range(i + 1, n):
            acc -= M[r0 + i, c] * out[c]
        out[i] = acc / piv
    return informed


@njit(cache=True)
def chain_pass(ulam, ueta, rows):
    """One exact forward-backward BP pass along every chain.

    Parameters
    ----------
    ulam : ndarray, shape (C, T + 1, n, n)
        Unary precisions per node (priors plus incoming messages from outside the chain), PSD.
    ueta : ndarray, shape (C, T + 1, n)
        Unary information vectors.
    rows : ndarray, shape (C, T, p, 2 n + 1)
        Whitened pairwise rows [F_k G_k | c_k] between nodes k and k + 1 (zero rows: no factor).

    Returns
    -------
    mean : ndarray, shape (C, T + 1, n)
        Belief means (0 where a coordinate is undetermined).
    bel : ndarray, shape (C, T + 1, n, n + 1)
        Square-root beliefs [R | d]: precision R^T R, information R^T d.
    fwd : ndarray, shape (C, T + 1, n, n + 1)
        [R | d] of unary (+) forward message at each node (the filtered belief).
    right : ndarray, shape (C, T + 1, n, n + 1)
        [R | d] of unary (+) backward message at each node (what node k sends to edge k - 1).
    informed : ndarray of bool, shape (C, T + 1)
        False where the belief leaves a direction undetermined.
    """
    C, T1, n = ueta.shape
    T = T1 - 1
    p = rows.shape[2]
    w = n + 1
    fwd = np.zeros((C, T1, n, w))
    right = np.zeros((C, T1, n, w))
    bel = np.zeros((C, T1, n, w))
    mean = np.zeros((C, T1, n))
    informed = np.ones((C, T1), dtype=np.bool_)
    bmsg = np.zeros((C, T1, p, w))  # backward message rows into each node (none into z_T)
    edge = np.zeros((n + p, 2 * n + 1))
    node = np.zeros((n + p, w))
    tmp = np.zeros(n)
    usq = np.zeros((T1, n, w))
    for ch in range(C):  # the chains are independent (robots): one thread (a pool lost 50x under load)
        # forward: filtered beliefs
        for k in range(T1):  # each node's unary in square-root form, once
            _psd_sqrt(ulam[ch, k], ueta[ch, k], usq[k], 0)
        fwd[ch, 0] = usq[0]
        for k in range(T):
            edge[:] = 0.0
            edge[:n, :n] = fwd[ch, k, :, :n]
            edge[:n, 2 * n] = fwd[ch, k, :, n]
            edge[n:, :] = rows[ch, k]
            _triangularise(edge, 0, n + p, 0, n)  # eliminate z_k
            node[:] = 0.0
            node[:p, :] = edge[n:, n:]  # the message's rows on z_{k+1}
            node[p:p + n] = usq[k + 1]
            _triangularise(node, 0, n + p, 0, n)
            fwd[ch, k + 1] = node[:n]
        # backward: the message from the right into each node, and unary (+) that message
        right[ch, T] = usq[T]
        for k in range(T - 1, -1, -1):
            edge[:] = 0.0
            for r in range(p):  # columns reordered so that z_{k+1} comes first: [G | F | c]
                for c in range(n):
                    edge[r, c] = rows[ch, k, r, n + c]
                    edge[r, n + c] = rows[ch, k, r, c]
                edge[r, 2 * n] = rows[ch, k, r, 2 * n]
            edge[p:p + n, :n] = right[ch, k + 1, :, :n]
            edge[p:p + n, 2 * n] = right[ch, k + 1, :, n]
            _triangularise(edge, 0, n + p, 0, n)  # eliminate z_{k+1}: rows n.. involve z_k only
            bmsg[ch, k] = edge[n:n + p, n:]
            node[:] = 0.0
            node[:p, :] = bmsg[ch, k]
            node[p:p + n] = usq[k]
            _triangularise(node, 0, n + p, 0, n)
            right[ch, k] = node[:n]
        # beliefs: filtered (unary + forward message) (+) backward message
        for k in range(T1):
            node[:] = 0.0
            node[:n] = fwd[ch, k]
            node[n:n + p] = bmsg[ch, k]
            _triangularise(node, 0, n + p, 0, n)
            bel[ch, k] = node[:n]
            informed[ch, k] = _solve_upper(node, 0, n, tmp)
            mean[ch, k] = tmp
    return mean, bel, fwd, right, informed


@njit(cache=True)
def triangularise_batch(M, n_elim):
    """Householder-triangularise the first ``n_elim`` columns of every M[f] (F, rows, cols), in place."""
    for f in range(M.shape[0]):
        _triangularise(M[f], 0, M.shape[1], 0, n_elim)


@njit(cache=True)
def psd_sqrt_batch(lam, eta):
    """Square-root forms [R | d] (F, n, n + 1) of PSD pairs (lam (F, n, n), eta (F, n)); see ``_psd_sqrt``."""
    F, n = eta.shape
    out = np.zeros((F, n, n + 1))
    for f in range(F):
        _psd_sqrt(lam[f], eta[f], out[f], 0)
    return out


def upper_inverse(R: np.ndarray) -> np.ndarray:
    """R^-1 for a batch of upper-triangular R (..., n, n) with zero rows allowed (they give zero rows).

    A zero pivot marks a direction with no information: its covariance is unbounded; callers test
    ``informed`` first. Solved, not inverted element by element: ``np.linalg.solve`` on the batch.
    """
    n = R.shape[-1]
    diag = np.abs(np.diagonal(R, axis1=-2, axis2=-1))
    ok = diag > RTOL * np.maximum(diag.max(axis=-1, keepdims=True), 1e-300)
    Rs = np.where(ok[..., :, None], R, 0.0) + np.where(ok, 0.0, 1.0)[..., :, None] * np.eye(n)
    return np.linalg.solve(Rs, np.broadcast_to(np.eye(n), R.shape))


@njit(cache=True)
def solve_upper_batch(R, b):
    """x with R[f] x[f] = b[f] for a batch of upper-triangular R (F, n, n); zero pivots give 0."""
    F, n = b.shape
    x = np.zeros((F, n))
    M = np.zeros((n, n + 1))
    for f in range(F):
        M[:, :n] = R[f]
        M[:, n] = b[f]
        _solve_upper(M, 0, n, x[f])
    return x
