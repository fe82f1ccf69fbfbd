"""The collision hinge in its coordinates, compiled (numba): its value and derivatives at relative
positions (:class:`~unigbp_bench.factors.Collision` evaluates through :func:`hinges`), and the minimum of
a sum of hinge energies plus a quadratic (:func:`minimise`, the inner problem of the ``cluster``
schedule's coordinate step, :mod:`unigbp_bench.solvers.gbp.cluster`; its objective and derivatives
compiled, :func:`objective`).

The hinge and the objective that calls it live in this one module because numba caches a compiled
function by its own source file: a kernel that called a hinge defined in another file would keep the
old hinge after that file changed.

The hinge at relative position p = p_i - p_j (d = |p|, e = p / d, r* its distance d_s):

    h = 1 - d / r*,   dh/dp = -e / r*,   d^2 h / dp^2 = -(I - e e^T) / (r* d)      (d < r*)

and zero for d >= r*. Below ``d_eps`` the direction is the fallback unit vector and the curvature zero.
"""

from __future__ import annotations

import numpy as np
from numba import njit


@njit(cache=True)
def hinge(px, py, radius, fx, fy, d_eps, J, H):
    """h of one hinge at relative position (px, py); where J (2,) and H (2, 2) are not empty, dh/dp and
    d^2 h / dp^2 are written into them (left as they are out of contact: pass zeros)."""
    d = np.sqrt(px * px + py * py)
    if d >= radius:
        return 0.0
    h = 1.0 - d / radius
    if J.size:
        tiny = d < d_eps
        ex, ey = (fx, fy) if tiny else (px / d, py / d)
        J[0], J[1] = -ex / radius, -ey / radius
        if not tiny:  # no curvature where the direction is undefined
            c = -1.0 / (radius * d)
            H[0, 0], H[0, 1], H[1, 1] = c * (1.0 - ex * ex), c * -ex * ey, c * (1.0 - ey * ey)
            H[1, 0] = H[0, 1]
    return h


@njit(cache=True)
def hinges(p, radius, fx, fy, d_eps, derivatives):
    """h (F, 1), dh/dp (F, 1, 2) and d^2 h / dp^2 (F, 1, 2, 2) of F hinges at relative positions p (F, 2)
    (the derivatives empty where ``derivatives`` is False)."""
    F = p.shape[0]
    k = F if derivatives else 0
    h, J, H = np.zeros((F, 1)), np.zeros((k, 1, 2)), np.zeros((k, 1, 2, 2))
    none = np.zeros((0, 0))
    for f in range(F):
        if derivatives:
            h[f, 0] = hinge(p[f, 0], p[f, 1], radius, fx, fy, d_eps, J[f, 0], H[f, 0])
        else:
            h[f, 0] = hinge(p[f, 0], p[f, 1], radius, fx, fy, d_eps, none[0], none)
    return h, J, H


@njit(cache=True)
def hinge_rows(point, ids, n, u, radius, fx, fy, d_eps):
    """The whitened rows of the hinges in contact among F hinges on (x_i, x_j), ``ids`` (F, 2), linearised at
    padded values ``point`` (V, Dv), position first: ``live`` (m,), the hinges in contact (ascending), and
    their rows A (m, 1, 2 n) = u dh/dv and c (m, 1) = u (dh/dv v - h); the others' rows are zero (u: the
    square root of the hinge's precision). What the generic linearisation gives, read in place; nothing of
    size F but the contact mask is made (a team's hinges are mostly out of contact)."""
    F = ids.shape[0]
    contact = np.zeros(F, dtype=np.bool_)
    for f in range(F):
        i, j = ids[f, 0], ids[f, 1]
        dx, dy = point[i, 0] - point[j, 0], point[i, 1] - point[j, 1]
        contact[f] = np.sqrt(dx * dx + dy * dy) < radius
    live = np.flatnonzero(contact)
    m = live.size
    A, c = np.zeros((m, 1, 2 * n)), np.zeros((m, 1))
    J, H = np.zeros(2), np.zeros((2, 2))
    for t in range(m):
        i, j = ids[live[t], 0], ids[live[t], 1]
        J[0], J[1] = 0.0, 0.0
        h = hinge(point[i, 0] - point[j, 0], point[i, 1] - point[j, 1], radius, fx, fy, d_eps, J, H)
        A[t, 0, 0], A[t, 0, 1], A[t, 0, n], A[t, 0, n + 1] = u * J[0], u * J[1], u * -J[0], u * -J[1]
        rhs = J[0] * point[i, 0] + J[1] * point[i, 1] + -J[0] * point[j, 0] + -J[1] * point[j, 1]
        c[t, 0] = u * (rhs - h)
    return live, A, c


@njit(cache=True)
def hinges_silent_along(x, step, ids, radius):
    """(F,) bool: the hinges on ``ids`` (F, 2) out of contact all along x + alpha step, alpha in [0, 1]
    (padded values (V, Dv), position first): d(0) - |s_i - s_j| >= r*, the triangle inequality."""
    F = ids.shape[0]
    out = np.zeros(F, dtype=np.bool_)
    for f in range(F):
        i, j = ids[f, 0], ids[f, 1]
        dx, dy = x[i, 0] - x[j, 0], x[i, 1] - x[j, 1]
        sx, sy = step[i, 0] - step[j, 0], step[i, 1] - step[j, 1]
        out[f] = np.sqrt(dx * dx + dy * dy) - np.sqrt(sx * sx + sy * sy) >= radius
    return out


@njit(cache=True)
def objective(s, L, p_gn, p0, w, radius, fx, fy, d_eps, derivatives, grad, hess):
    """F(s) of :func:`minimise`; with ``derivatives``, its gradient and Hessian written into grad (r,)
    and hess (r, r). Loops, not matrix products: numba compiles those for seconds."""
    F, r = p0.shape[0], s.size
    value = 0.0
    for i in range(r):
        value += 0.5 * s[i] * s[i]
    if derivatives:
        for i in range(r):
            grad[i] = s[i]
            for j in range(r):
                hess[i, j] = 1.0 if i == j else 0.0
    J, H, J0, H0 = np.zeros(2), np.zeros((2, 2)), np.zeros(2), np.zeros((2, 2))
    g, Hp, p = np.zeros(2), np.zeros((2, 2)), np.zeros(2)
    for f in range(F):
        for a in range(2):  # p_f = p_gn,f + L_f s
            p[a] = p_gn[2 * f + a]
            for i in range(r):
                p[a] += L[2 * f + a, i] * s[i]
        J[:], H[:, :], J0[:], H0[:, :] = 0.0, 0.0, 0.0, 0.0
        h = hinge(p[0], p[1], radius[f], fx[f], fy[f], d_eps[f], J, H)
        h0 = hinge(p0[f, 0], p0[f, 1], radius[f], fx[f], fy[f], d_eps[f], J0, H0)
        lin = h0 + J0[0] * (p[0] - p0[f, 0]) + J0[1] * (p[1] - p0[f, 1])  # linearised at p0, as the pass
        value += 0.5 * w[f] * (h * h - lin * lin)
        if not derivatives:
            continue
        for a in range(2):
            g[a] = w[f] * (h * J[a] - lin * J0[a])
            for b in range(2):
                Hp[a, b] = w[f] * (J[a] * J[b] + h * H[a, b] - J0[a] * J0[b])
        for i in range(r):  # grad += L_f^T g, hess += L_f^T Hp L_f
            li0, li1 = L[2 * f, i], L[2 * f + 1, i]
            grad[i] += li0 * g[0] + li1 * g[1]
            u0, u1 = li0 * Hp[0, 0] + li1 * Hp[1, 0], li0 * Hp[0, 1] + li1 * Hp[1, 1]
            for j in range(r):
                hess[i, j] += u0 * L[2 * f, j] + u1 * L[2 * f + 1, j]
    return value


def minimise(L, p_gn, p0, w, radius, fx, fy, d_eps, max_iters, tol):
    """Minimise F(s) = 0.5 |s|^2 + sum_f psi_f(p_f) over s (r,), p = p_gn + L s (L (2F, r), p_gn (2F,):
    the F hinges' relative positions side by side), where psi_f is hinge f's energy 0.5 w_f h_f^2 less
    its linearisation's at p0_f (F, 2). Returns (s, True), or (s, False) where no minimum was found.

    F is C^1 and piecewise smooth: a hinge's energy changes its formula at contact. Newton's method on
    the piece the current point is on (the exact Hessian I + L^T (d^2 psi / dp^2) L, shifted to be
    positive definite where it is not: the hinge's curvature is negative along the tangent), with Armijo
    backtracking on F itself, so that a step may cross a kink; a step whose predicted decrease is below
    F's rounding is taken whole (Newton's quadratic phase). Converged where the step is below
    tol (1 + max |s|) with no decrease left to predict; at most ``max_iters`` steps. From whichever of
    s = 0 (the pass's minimum) and p0's coordinates (L's columns are orthogonal) has the lower F. F and
    its derivatives are compiled (:func:`objective`); the iteration around them is NumPy (a compiled
    eigensolver took seconds to compile for microseconds saved).
    """
    r = L.shape[1]
    grad, hess = np.zeros(r), np.zeros((r, r))

    def F(s, derivatives=False):
        return objective(s, L, p_gn, p0, w, radius, fx, fy, d_eps, derivatives, grad, hess)

    s = np.zeros(r)
    from_x = (L.T @ (p0.ravel() - p_gn)) / np.einsum("kr,kr->r", L, L)
    if F(from_x) < F(s):
        s = from_x
    value = F(s, True)
    for _ in range(max_iters):
        lam, V = np.linalg.eigh(hess)
        shift = 0.0 if lam[0] > 0.0 else 1e-12 * lam[-1] - 2.0 * lam[0]
        step = -V @ ((V.T @ grad) / (lam + shift))
        slope, alpha = float(grad @ step), 1.0
        below_rounding = -slope <= 1e-13 * (1.0 + abs(value))  # the decrease the step predicts
        if below_rounding and np.abs(step).max() <= tol * (1.0 + np.abs(s).max()):
            return s, True
        if not below_rounding:
            for _ in range(40):
                if F(s + alpha * step) <= value + 1e-4 * alpha * slope:
                    break
                alpha *= 0.5
            else:
                return s, False  # no decrease along a descent direction: F's rounding, far from a minimum
        s = s + alpha * step
        value = F(s, True)
    return s, False
