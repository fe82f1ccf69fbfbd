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

* forward message into z_{k+1}, and z_{k+1}'s filtered belief: QR of the stacked rows
  [[R^f_k, 0 | d^f_k], [F_k, G_k | c_k], [0, R^u_{k+1} | d^u_{k+1}]] (filtered belief at k, the edge,
  the unary at k + 1), z_k's columns first. The top n rows are the conditional p(z_k | z_{k+1}),
  the next n the filtered belief R^f_{k+1}: one QR per edge;
* backward: the belief of z_{k+1} combined with the conditional is the pairwise belief of
  (z_k, z_{k+1}); QR with z_{k+1}'s columns first leaves z_k's belief (its marginal) below. This is
  the forward message times the backward message of BP, computed without forming the backward
  message itself (the square-root Rauch-Tung-Striebel smoother): one QR per edge instead of three;
* means by back substitution of the conditionals, from the right end back (the smoother's own
  recursion). Solving each belief for its mean instead loses digits where a coordinate is tiny
  next to its neighbours; back substitution keeps the componentwise backward error at rounding.

The kernel is batched over chains (C, T + 1, n); the loop over chains and steps is compiled: it is
the engine's hot path, and as NumPy it would be a few dozen small calls per step (the timings are in
docs/results.md, "Speed").
"""

from __future__ import annotations

import numpy as np
from numba import njit

#: Relative pivot tolerance of square-root factors (R, with Lambda = R^T R): a diagonal entry of R
#: below ROOT_RTOL times its row's scale carries no information (a direction no factor has reached);
#: its coordinate is left undetermined. It bounds a square root, so it is tighter than the
#: canonical-form tolerance :data:`~unigbp_bench.solvers.linalg.PRECISION_RTOL` on precisions.
ROOT_RTOL = 1e-13


@njit(cache=True)
def _triangularise(M, r0, nrows, c0, c1):
    """Householder QR, in place, of rows r0 .. r0+nrows-1 on columns c0 .. c1-1 of M.

    Reflections are applied to every column >= c0 (the right-hand side is the last column). After
    it, row r0 + j holds the j-th row of the triangular factor, and the rows below the first
    (c1 - c0) hold zeros in columns c0 .. c1-1: what is left of them involves later columns only.
    A reflection touches only the rows with a nonzero in its column: stacked triangular factors
    (the chain's messages and beliefs) are mostly zeros below the diagonal, and skipping them is
    exact (a zero row is left as it is by every reflection).

    A column that is zero from its pivot row down (a direction nothing determines), or holds only
    roundoff there (below ROOT_RTOL of the column's norm before any reflection), is set to exact zeros:
    its pivot row gets a zero diagonal. That row still holds information on later columns, so it
    joins their reflections, which fold that information into their pivots and leave the row zero
    on columns c0 .. c1-1 (a zero row of the factor: the undetermined direction).
    """
    ncols = M.shape[1]
    rend = r0 + nrows
    live = np.empty(nrows, dtype=np.int64)  # rows other than the pivot with a nonzero in the column
    deferred = np.empty(nrows, dtype=np.int64)  # pivot rows of zero columns (see above)
    nd = 0
    for j in range(c1 - c0):
        col, row = c0 + j, r0 + j
        if row >= rend:
            break
        m = 0
        s = 0.0
        for t in range(nd):
            a = M[deferred[t], col]
            if a != 0.0:
                live[m] = deferred[t]
                m += 1
                s += a * a
        for i in range(row + 1, rend):
            a = M[i, col]
            if a != 0.0:
                live[m] = i
                m += 1
                s += a * a
        x0 = M[row, col]
        s += x0 * x0
        above = 0.0  # the column's part in the finished rows: with s, its norm before any reflection
        for i in range(r0, row):
            above += M[i, col] * M[i, col]
        if s <= ROOT_RTOL * ROOT_RTOL * (s + above):  # nothing but roundoff left below: a zero column
            M[row, col] = 0.0
            for t in range(m):
                M[live[t], col] = 0.0
            deferred[nd] = row
            nd += 1
            continue
        if m == 0:  # nothing to eliminate in this column
            continue
        nrm = np.sqrt(s)
        alpha = -nrm if x0 > 0 else nrm
        v0 = x0 - alpha
        vnorm2 = s - x0 * x0 + v0 * v0
        for c in range(col + 1, ncols):
            dot = v0 * M[row, c]
            for t in range(m):
                dot += M[live[t], col] * M[live[t], c]
            if dot == 0.0:
                continue
            f = 2.0 * dot / vnorm2
            M[row, c] -= f * v0
            for t in range(m):
                M[live[t], c] -= f * M[live[t], col]
        M[row, col] = alpha
        for t in range(m):
            M[live[t], col] = 0.0


@njit(cache=True)
def _psd_sqrt(lam, eta, out):
    """Write a square-root form [R | d] of the PSD pair (lam, eta) into out[:n, :n + 1], in place.

    Cholesky (upper, right-looking, in ``out`` itself) with a relative pivot test: a pivot below
    ROOT_RTOL times its diagonal is a direction with no information and gives a zero row (the limit of
    a vanishing prior).
    """
    n = lam.shape[0]
    for i in range(n):
        for c in range(i):
            out[i, c] = 0.0
        for c in range(i, n):
            out[i, c] = lam[i, c]
        out[i, n] = eta[i]
    for p in range(n):
        piv = out[p, p]
        if piv <= ROOT_RTOL * max(lam[p, p], 1e-300):
            for c in range(p, n + 1):
                out[p, c] = 0.0
            continue
        r = np.sqrt(piv)
        for c in range(p, n + 1):
            out[p, c] /= r
        for a in range(p + 1, n):
            ra = out[p, a]
            if ra != 0.0:
                for b in range(a, n):
                    out[a, b] -= ra * out[p, b]
                out[a, n] -= ra * out[p, n]


@njit(cache=True)
def _full_rank(R, n):
    """True when every pivot of the upper-triangular R[:n, :n] carries information (see _solve_upper)."""
    scale = 0.0
    for i in range(n):
        scale = max(scale, abs(R[i, i]))
    for i in range(n):
        if abs(R[i, i]) <= ROOT_RTOL * scale or scale == 0.0:
            return False
    return True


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
        if abs(piv) <= ROOT_RTOL * scale or scale == 0.0:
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
    """One exact pass along every chain: forward messages, then the beliefs from the right end back.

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
    cond : ndarray, shape (C, T, n, 2 n + 1)
        The conditionals p(z_k | z_{k+1}) = [R_kk R_k,k+1 | d] of the forward pass: with the belief of
        z_{k+1} below them, the pairwise belief of (z_k, z_{k+1}) in square-root form.
    informed : ndarray of bool, shape (C, T + 1)
        False where the belief leaves a direction undetermined.
    """
    C, T1, n = ueta.shape
    T = T1 - 1
    p = rows.shape[2]
    w = n + 1
    bel = np.zeros((C, T1, n, w))
    cond = np.zeros((C, max(T, 0), n, 2 * n + 1))
    mean = np.zeros((C, T1, n))
    informed = np.ones((C, T1), dtype=np.bool_)
    edge = np.zeros((2 * n + p, 2 * n + 1))  # [filtered z_k | 0; the edge's rows; 0 | unary z_{k+1}]
    back = np.zeros((2 * n, 2 * n + 1))  # [R_k,k+1 R_kk | d; belief z_{k+1} | 0]
    fwd = np.zeros((n, w))  # the filtered belief of the current node: unary (+) forward message
    usq = np.zeros((n, w))
    cm = np.zeros((n, w))  # [R_kk | d - R_k,k+1 mean_{k+1}]
    tmp = np.zeros(n)
    for ch in range(C):  # the chains are independent (robots); one thread: the calls are small
        _psd_sqrt(ulam[ch, 0], ueta[ch, 0], fwd)
        for k in range(T):
            # eliminating z_k leaves the conditional on top and the message into z_{k+1} below it;
            # with z_{k+1}'s unary stacked under them, the next columns give z_{k+1}'s filtered belief
            # (element loops, not slice assignments: numba compiles those in a fraction of the time)
            for i in range(2 * n + p):
                for j in range(2 * n + 1):
                    edge[i, j] = 0.0
            for i in range(n):
                for j in range(n):
                    edge[i, j] = fwd[i, j]
                edge[i, 2 * n] = fwd[i, n]
            for i in range(p):
                for j in range(2 * n + 1):
                    edge[n + i, j] = rows[ch, k, i, j]
            _psd_sqrt(ulam[ch, k + 1], ueta[ch, k + 1], usq)
            for i in range(n):
                for j in range(n):
                    edge[n + p + i, n + j] = usq[i, j]
                edge[n + p + i, 2 * n] = usq[i, n]
            _triangularise(edge, 0, 2 * n + p, 0, 2 * n)
            for i in range(n):
                for j in range(2 * n + 1):
                    cond[ch, k, i, j] = edge[i, j]
                for j in range(n):
                    fwd[i, j] = edge[n + i, n + j]
                fwd[i, n] = edge[n + i, 2 * n]
        for i in range(n):
            for j in range(w):
                bel[ch, T, i, j] = fwd[i, j]
        informed[ch, T] = _solve_upper(bel[ch, T], 0, n, tmp)
        for i in range(n):
            mean[ch, T, i] = tmp[i]
        for k in range(T - 1, -1, -1):
            # the mean by back substitution of the conditional: R_kk z_k = d - R_k,k+1 mean_{k+1}
            for i in range(n):
                acc = cond[ch, k, i, 2 * n]
                for j in range(n):
                    acc -= cond[ch, k, i, n + j] * mean[ch, k + 1, j]
                    cm[i, j] = cond[ch, k, i, j]
                cm[i, n] = acc
            _solve_upper(cm, 0, n, tmp)
            # b(z_k, z_{k+1}) = p(z_k | z_{k+1}) b(z_{k+1}); eliminating z_{k+1} leaves b(z_k):
            # back = [R_k,k+1 R_kk | d; belief z_{k+1} | 0]
            for i in range(n):
                mean[ch, k, i] = tmp[i]
                for j in range(n):
                    back[i, j] = cond[ch, k, i, n + j]
                    back[i, n + j] = cond[ch, k, i, j]
                    back[n + i, j] = bel[ch, k + 1, i, j]
                    back[n + i, n + j] = 0.0
                back[i, 2 * n] = cond[ch, k, i, 2 * n]
                back[n + i, 2 * n] = bel[ch, k + 1, i, n]
            _triangularise(back, 0, 2 * n, 0, 2 * n)
            for i in range(n):
                for j in range(n):
                    bel[ch, k, i, j] = back[n + i, n + j]
                bel[ch, k, i, n] = back[n + i, 2 * n]
            informed[ch, k] = _full_rank(bel[ch, k], n)
    return mean, bel, cond, informed


@njit(cache=True)
def conditional_means(R, d, ids, offs, means, out_ids):
    """Means of variables from their conditionals R_ll z + H rest ~ d, written to means[out_ids[f], :dl].

    ``R`` (F, dl, dl + D) is [R_ll | H] with R_ll upper triangular, ``d`` (F, dl); the rest are the
    variables ``ids[f, p]`` (their means read from ``means`` (V, Dv)), slot p in columns
    dl + offs[p] .. dl + offs[p + 1] of H. z = R_ll^-1 (d - H mu_rest); undetermined coordinates get 0.
    """
    F, dl = d.shape
    M = np.empty((dl, dl + 1))
    z = np.empty(dl)
    for f in range(F):
        for i in range(dl):
            acc = d[f, i]
            for p in range(ids.shape[1]):
                v = ids[f, p]
                for j in range(offs[p], offs[p + 1]):
                    acc -= R[f, i, dl + j] * means[v, j - offs[p]]
            for c in range(dl):
                M[i, c] = R[f, i, c]
            M[i, dl] = acc
        _solve_upper(M, 0, dl, z)
        for i in range(dl):
            means[out_ids[f], i] = z[i]


@njit(cache=True)
def triangularise_batch(M, n_elim):
    """Householder-triangularise the first ``n_elim`` columns of every M[f] (F, rows, cols), in place."""
    for f in range(M.shape[0]):
        _triangularise(M[f], 0, M.shape[1], 0, n_elim)


@njit(cache=True)
def factor_solve(cond, last, rhs):
    """Solve G z = w for many right-hand sides with the square-root factor of one chain's last pass.

    The forward pass's conditionals and the last node's belief are the block upper-bidiagonal R of
    G = R^T R (the linearised chain's precision): row block k is [R_kk R_k,k+1] for k < T, the last
    [R_TT]. Forward substitution R^T y = w, then back substitution R z = y: exact for any w, where a
    pass with w as the nodes' information vectors keeps only its part inside each node's own
    precision. Every pivot must carry information (``informed``).

    Parameters
    ----------
    cond : ndarray, shape (T, n, 2 n + 1)
        The chain's conditionals [R_kk R_k,k+1 | d] (``chain_pass``'s ``cond[c]``).
    last : ndarray, shape (n, n + 1)
        The last node's square-root belief [R_TT | d] (``chain_pass``'s ``bel[c, T]``).
    rhs : ndarray, shape (m, T + 1, n)
        The right-hand sides w_j.

    Returns
    -------
    ndarray, shape (m, T + 1, n)
    """
    m, T1, n = rhs.shape
    T = T1 - 1
    y = np.zeros((m, T1, n))
    z = np.zeros((m, T1, n))
    for j in range(m):
        for k in range(T1):  # R_kk^T y_k = w_k - R_{k-1,k}^T y_{k-1} (lower triangular)
            for i in range(n):
                acc = rhs[j, k, i]
                if k > 0:
                    for r in range(n):
                        acc -= cond[k - 1, r, n + i] * y[j, k - 1, r]
                for r in range(i):
                    acc -= (cond[k, r, i] if k < T else last[r, i]) * y[j, k, r]
                y[j, k, i] = acc / (cond[k, i, i] if k < T else last[i, i])
        for k in range(T, -1, -1):  # R_kk z_k = y_k - R_k,k+1 z_{k+1} (upper triangular)
            for i in range(n - 1, -1, -1):
                acc = y[j, k, i]
                if k < T:
                    for c in range(n):
                        acc -= cond[k, i, n + c] * z[j, k + 1, c]
                for c in range(i + 1, n):
                    acc -= (cond[k, i, c] if k < T else last[i, c]) * z[j, k, c]
                z[j, k, i] = acc / (cond[k, i, i] if k < T else last[i, i])
    return z


@njit(cache=True)
def canonical_at(sq, ids, lam, eta):
    """Write the canonical forms of square-root pairs [R | d] (F, n, n + 1), Lambda = R^T R and
    eta = R^T d, into the top-left blocks of ``lam[ids[f]]`` (V, D, D) and ``eta[ids[f]]`` (V, D)."""
    F, n = sq.shape[0], sq.shape[1]
    for f in range(F):
        v = ids[f]
        for i in range(n):
            acc = 0.0
            for r in range(i + 1):
                acc += sq[f, r, i] * sq[f, r, n]
            eta[v, i] = acc
            for j in range(n):
                acc = 0.0
                for r in range(min(i, j) + 1):
                    acc += sq[f, r, i] * sq[f, r, j]
                lam[v, i, j] = acc


@njit(cache=True)
def psd_sqrt_batch(lam, eta):
    """Square-root forms [R | d] (F, n, n + 1) of PSD pairs (lam (F, n, n), eta (F, n)); see ``_psd_sqrt``."""
    F, n = eta.shape
    out = np.zeros((F, n, n + 1))
    for f in range(F):
        _psd_sqrt(lam[f], eta[f], out[f])
    return out


def upper_inverse(R: np.ndarray) -> np.ndarray:
    """R^-1 for a batch of upper-triangular R (..., n, n) with zero rows allowed.

    A pivot below ``ROOT_RTOL`` times the largest marks a direction with no information: its row is
    taken as the identity's (its covariance is unbounded; callers test ``informed`` first). Solved by
    back substitution, one column of the identity at a time (compiled: small matrices, many calls).
    """
    n = R.shape[-1]
    out = _upper_inverse(np.ascontiguousarray(R, dtype=np.float64).reshape(-1, n, n))
    return out.reshape(R.shape)


@njit(cache=True)
def _upper_inverse(R):
    F, n = R.shape[0], R.shape[1]
    out = np.zeros((F, n, n))
    for f in range(F):
        scale = 0.0
        for i in range(n):
            scale = max(scale, abs(R[f, i, i]))
        ok = np.empty(n, dtype=np.bool_)
        for i in range(n):
            ok[i] = abs(R[f, i, i]) > ROOT_RTOL * max(scale, 1e-300)
        for j in range(n):  # column j of the inverse: R x = e_j, the rows without information unit rows
            for i in range(n - 1, -1, -1):
                acc = 1.0 if i == j else 0.0
                if not ok[i]:
                    out[f, i, j] = acc
                    continue
                for c in range(i + 1, n):
                    acc -= R[f, i, c] * out[f, c, j]
                out[f, i, j] = acc / R[f, i, i]
    return out
