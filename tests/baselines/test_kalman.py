"""Kalman filter + RTS smoother against a dense solve; filterpy's naive smoother shown wrong with B u."""

import numpy as np
import pytest

from unigbp_bench.baselines.kalman import kalman_filter, naive_filterpy_rts, rts_smoother


def problem(rng, N=25, dt=0.1, inputs=True):
    A = np.eye(4)
    A[0, 2] = A[1, 3] = dt
    B = np.zeros((4, 2))
    B[2, 0] = B[3, 1] = dt
    u = rng.normal(scale=3.0, size=(N, 2)) if inputs else np.zeros((N, 2))
    x = np.zeros((N + 1, 4))
    x[0] = [1.0, 2.0, 0.5, -0.5]
    for k in range(N):
        x[k + 1] = A @ x[k] + B @ u[k] + rng.normal(scale=0.01, size=4)
    z = x + rng.normal(scale=0.05, size=x.shape)
    return A, B, u, z, x[0] + 0.01, 1e-2 * np.eye(4), 1e-4 * np.eye(4), 0.05 ** 2 * np.eye(4)


def dense_smoother(A, B, u, z, m0, P0, Qp, Rm):
    """The MAP of the same linear-Gaussian model by a dense solve: means and marginal covariances."""
    N1, n = z.shape
    H = np.zeros((N1 * n, N1 * n))
    g = np.zeros(N1 * n)
    sl = lambda k: slice(k * n, (k + 1) * n)  # noqa: E731
    P0i, Qi, Ri = (np.linalg.inv(M) for M in (P0, Qp, Rm))
    H[sl(0), sl(0)] += P0i
    g[sl(0)] += P0i @ m0
    for k in range(N1):
        H[sl(k), sl(k)] += Ri
        g[sl(k)] += Ri @ z[k]
    for k in range(N1 - 1):
        J = np.hstack([-A, np.eye(n)])
        idx = np.r_[np.arange(k * n, (k + 1) * n), np.arange((k + 1) * n, (k + 2) * n)]
        H[np.ix_(idx, idx)] += J.T @ Qi @ J
        g[idx] += J.T @ Qi @ (B @ u[k])
    mean = np.linalg.solve(H, g).reshape(N1, n)
    cov = np.linalg.inv(H)
    return mean, np.array([cov[sl(k), sl(k)] for k in range(N1)])


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_rts_with_inputs_equals_the_dense_map(seed):
    rng = np.random.default_rng(seed)
    A, B, u, z, m0, P0, Qp, Rm = problem(rng)
    run = kalman_filter(A, B, u, z, m0, P0, Qp, Rm)
    xs, Ps = rts_smoother(A, run)
    mean, cov = dense_smoother(A, B, u, z, m0, P0, Qp, Rm)
    np.testing.assert_allclose(xs, mean, atol=1e-10)
    np.testing.assert_allclose(Ps, cov, atol=1e-13)
    # the filter's last estimate is the smoother's last too
    np.testing.assert_allclose(run.mu[-1], xs[-1], atol=1e-14)


def test_filterpy_naive_rts_ignores_the_input_term():
    rng = np.random.default_rng(0)
    A, B, u, z, m0, P0, Qp, Rm = problem(rng)
    run = kalman_filter(A, B, u, z, m0, P0, Qp, Rm)
    mean, _ = dense_smoother(A, B, u, z, m0, P0, Qp, Rm)
    naive, _ = naive_filterpy_rts(run)
    assert np.abs(naive - mean).max() > 1e-3  # filterpy issue #164
    # ... and without inputs both agree: the difference is exactly the B u term
    A, B, u, z, m0, P0, Qp, Rm = problem(np.random.default_rng(0), inputs=False)
    run = kalman_filter(A, B, u, z, m0, P0, Qp, Rm)
    np.testing.assert_allclose(naive_filterpy_rts(run)[0], rts_smoother(A, run)[0], atol=1e-12)
