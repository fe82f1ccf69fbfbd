"""The exact chain kernel (square-root BP) against dense solves."""

import numpy as np
import pytest

from unigbp_bench.solvers.chain import chain_pass, conditional_means, psd_sqrt_batch, triangularise_batch


def dense(ulam, ueta, rows):
    """The chain's normal equations, assembled densely: H z = h."""
    T1, n = ueta.shape
    H, h = np.zeros((T1 * n, T1 * n)), np.zeros(T1 * n)
    for k in range(T1):
        H[k * n:(k + 1) * n, k * n:(k + 1) * n] += ulam[k]
        h[k * n:(k + 1) * n] += ueta[k]
    for k in range(T1 - 1):
        J = np.zeros((rows.shape[1], T1 * n))
        J[:, k * n:(k + 2) * n] = rows[k, :, :2 * n]
        H += J.T @ J
        h += J.T @ rows[k, :, 2 * n]
    return H, h


@pytest.mark.parametrize("n,p,T", [(1, 1, 5), (3, 3, 6), (4, 2, 9), (2, 5, 1)])
def test_chain_pass_gives_exact_means_and_marginals(n, p, T):
    rng = np.random.default_rng(10 * n + p)
    C = 3
    A = rng.normal(size=(C, T + 1, n, n))
    ulam = 0.2 * A @ np.swapaxes(A, -1, -2)
    ulam[:, 0] += np.eye(n)  # a prior at the start: the chain is determined
    ueta = rng.normal(size=(C, T + 1, n))
    rows = rng.normal(size=(C, T, p, 2 * n + 1))
    mean, bel, _, informed = chain_pass(ulam, ueta, rows)
    assert informed.all()
    for c in range(C):
        H, h = dense(ulam[c], ueta[c], rows[c])
        assert np.allclose(mean[c].ravel(), np.linalg.solve(H, h), atol=1e-10)
        Sigma = np.linalg.inv(H)
        for k in range(T + 1):
            R = bel[c, k, :, :n]
            assert np.allclose(np.linalg.inv(R.T @ R), Sigma[k * n:(k + 1) * n, k * n:(k + 1) * n], atol=1e-9)


def test_an_undetermined_direction_is_reported():
    """No prior on one coordinate and no factor touching it: the belief leaves it open."""
    ulam = np.zeros((1, 2, 2, 2))
    ulam[0, :, 0, 0] = 1.0
    ueta = np.ones((1, 2, 2))
    rows = np.zeros((1, 1, 1, 5))
    rows[0, 0, 0, [0, 2]] = [1.0, -1.0]  # z_0[0] - z_1[0] = 0
    mean, _, _, informed = chain_pass(ulam, ueta, rows)
    assert not informed.any()
    assert np.allclose(mean[0, :, 0], 1.0)  # the determined coordinate is still right


def test_square_root_helpers():
    rng = np.random.default_rng(3)
    M = rng.normal(size=(4, 6, 5))
    R_ref = np.linalg.qr(M[:, :, :3], mode="r")
    triangularise_batch(M, 3)
    assert np.allclose(np.abs(M[:, :3, :3]), np.abs(R_ref), atol=1e-12)  # R up to row signs
    assert np.allclose(M[:, 3:, :3], 0.0)
    lam = rng.normal(size=(4, 3, 3))
    lam = lam @ np.swapaxes(lam, 1, 2)
    eta = rng.normal(size=(4, 3))
    sq = psd_sqrt_batch(lam, eta)
    R, d = sq[:, :, :3], sq[:, :, 3]
    assert np.allclose(np.swapaxes(R, 1, 2) @ R, lam, atol=1e-12)
    assert np.allclose(np.einsum("fji,fj->fi", R, d), eta, atol=1e-12)
    # conditionals R z + H rest = d: z from the rest's means, against a dense solve
    H = rng.normal(size=(4, 3, 5))
    means = rng.normal(size=(7, 3))
    means_before = means.copy()
    ids = np.array([[2, 4], [3, 2], [2, 2], [4, 3]])  # the rest: not among the outputs
    offs = np.array([0, 3, 5])
    conditional_means(np.concatenate([R, H], axis=2), d, ids, offs, means, np.array([0, 1, 5, 6]))
    for f, out in enumerate([0, 1, 5, 6]):
        rest = np.concatenate([means_before[ids[f, 0]], means_before[ids[f, 1], :2]])
        assert np.allclose(means[out], np.linalg.solve(R[f], d[f] - H[f] @ rest), atol=1e-9)
