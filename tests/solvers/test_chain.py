"""The exact chain kernel (square-root BP) against dense solves."""

import numpy as np
import pytest

from unigbp_bench.solvers.chain import chain_pass, conditional_means, psd_sqrt_batch, triangularise_batch, upper_inverse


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


@pytest.mark.parametrize("seed", range(4))
def test_random_stiff_chains_with_zero_rows_against_dense(seed):
    """Random determined chains, n = 1..4, T = 0..6, C = 1..3: rank-deficient unaries (a full prior on
    node 0 only), whole edge rows zero, rows scaled by 1e6 (precision 1e12) next to rows scaled by
    1e-2. Means: componentwise backward error of the dense normal equations at rounding level;
    marginals and pairwise (conditional above belief) covariances against the dense inverse."""
    rng = np.random.default_rng(100 + seed)
    for _ in range(25):
        n, p, T, C = int(rng.integers(1, 5)), int(rng.integers(1, 6)), int(rng.integers(0, 7)), int(rng.integers(1, 4))
        A = rng.normal(size=(C, T + 1, n, n))
        A[..., rng.integers(0, n + 1):] = 0.0
        ulam = A @ np.swapaxes(A, -1, -2)
        ulam[:, 0] += np.eye(n) * 10 ** rng.uniform(-4, 4)
        ueta = np.einsum("ctij,ctj->cti", ulam, rng.normal(size=(C, T + 1, n)))  # eta in the range of Lambda
        rows = rng.normal(size=(C, T, p, 2 * n + 1))
        rows[rng.random((C, T, p)) < 0.3] = 0.0
        rows[rng.random((C, T, p)) < 0.3] *= 1e6
        rows[rng.random((C, T, p)) < 0.3] *= 1e-2
        mean, bel, cond, informed = chain_pass(ulam, ueta, rows)
        assert mean.shape == (C, T + 1, n) and cond.shape == (C, T, n, 2 * n + 1)
        for c in range(C):
            H, h = dense(ulam[c], ueta[c], rows[c])
            ev = np.linalg.eigvalsh(H)
            if ev.min() <= 1e-9 * ev.max():
                continue  # undetermined: see test_attack_failures
            assert informed[c].all()
            z = mean[c].ravel()
            berr = np.abs(H @ z - h) / (np.abs(H) @ np.abs(z) + np.abs(h))
            assert berr.max() < 1e-13
            if np.linalg.cond(H) > 1e8:
                continue  # the dense inverse itself is not a reference there
            S = np.linalg.inv(H)
            for k in range(T + 1):
                R = bel[c, k, :, :n]
                blk = S[k * n:(k + 1) * n, k * n:(k + 1) * n]
                assert np.allclose(np.linalg.inv(R.T @ R), blk, rtol=1e-7, atol=1e-9 * np.abs(blk).max())
            for k in range(T):  # [[R_kk, R_k,k+1], [0, R_k+1]]: the pair's square-root belief
                Rp = np.zeros((2 * n, 2 * n))
                Rp[:n] = cond[c, k, :, :2 * n]
                Rp[n:, n:] = bel[c, k + 1, :, :n]
                blk = S[k * n:(k + 2) * n, k * n:(k + 2) * n]
                Ri = np.linalg.inv(Rp)
                assert np.allclose(Ri @ Ri.T, blk, rtol=1e-7, atol=1e-9 * np.abs(blk).max())


def test_single_node_chains():
    """T = 0: no edges, the belief is the unary itself (C = 2 chains, n = 3)."""
    rng = np.random.default_rng(5)
    A = rng.normal(size=(2, 1, 3, 3))
    ulam = A @ np.swapaxes(A, -1, -2) + np.eye(3)
    ueta = rng.normal(size=(2, 1, 3))
    mean, bel, cond, informed = chain_pass(ulam, ueta, np.zeros((2, 0, 1, 7)))
    assert informed.all() and cond.shape == (2, 0, 3, 7)
    for c in range(2):
        assert np.allclose(mean[c, 0], np.linalg.solve(ulam[c, 0], ueta[c, 0]), atol=1e-12)
        R, d = bel[c, 0, :, :3], bel[c, 0, :, 3]
        assert np.allclose(R.T @ R, ulam[c, 0], atol=1e-12) and np.allclose(R.T @ d, ueta[c, 0], atol=1e-12)


def _rank_deficient_chain():
    """z_0 fixed by its prior; z_1[0] touched by no factor; z_1[1] = 3 = z_2[1]; z_2[0] ~ 0."""
    ulam, ueta = np.zeros((1, 3, 2, 2)), np.zeros((1, 3, 2))
    ulam[0, 0], ueta[0, 0] = np.eye(2), [1.0, 2.0]
    rows = np.zeros((1, 2, 2, 5))
    rows[0, 0, 0] = [0, 0, 0, 1, 3]
    rows[0, 1, 0] = [0, 1, 0, -1, 0]
    ulam[0, 2] = np.diag([1.0, 0.0])
    return ulam, ueta, rows


def test_an_undetermined_coordinate_leaves_the_others_exact():
    """A zero column in the middle of an elimination: its row still carries information on later
    columns and must not be dropped (it was: z_1[1] = z_2[1] came out 0, z_0 lost its prior)."""
    ulam, ueta, rows = _rank_deficient_chain()
    mean, bel, _, informed = chain_pass(ulam, ueta, rows)
    H, h = dense(ulam[0], ueta[0], rows[0])
    ref = np.linalg.lstsq(H, h, rcond=None)[0]  # [1, 2, *, 3, 0, 3]
    det = np.r_[0, 1, 3, 4, 5]
    assert np.allclose(mean[0].ravel()[det], ref[det], atol=1e-12)
    R0 = bel[0, 0, :, :2]
    assert np.allclose(R0.T @ R0, np.eye(2), atol=1e-12)
    assert informed[0].tolist() == [True, False, True]


def test_random_rank_deficient_chains():
    """Sparse random chains with undetermined directions: coordinates outside the null space of the
    dense normal equations match least squares (to the problem's conditioning), a node all of whose
    coordinates are determined is reported informed, and no undetermined node is."""
    rng = np.random.default_rng(1)
    checked = 0
    for _ in range(120):
        n, p, T = int(rng.integers(2, 4)), int(rng.integers(1, 4)), int(rng.integers(1, 5))
        A = rng.normal(size=(1, T + 1, n, n))
        A[..., rng.integers(0, n):] = 0
        ulam = A @ np.swapaxes(A, -1, -2)
        ueta = np.einsum("ctij,ctj->cti", ulam, rng.normal(size=(1, T + 1, n)))
        rows = rng.normal(size=(1, T, p, 2 * n + 1))
        rows[..., :2 * n][rng.random((1, T, p, 2 * n)) < 0.6] = 0
        mean, _, _, informed = chain_pass(ulam, ueta, rows)
        H, h = dense(ulam[0], ueta[0], rows[0])
        _, sv, Vt = np.linalg.svd(H)
        null = Vt[sv < 1e-9 * max(sv.max(), 1.0)]
        if len(null) == 0:
            continue
        checked += 1
        det = np.abs(null).sum(0) < 1e-9
        ref = np.linalg.lstsq(H, h, rcond=None)[0]
        cond = sv.max() / sv[sv >= 1e-9 * max(sv.max(), 1.0)].min()
        err = np.abs(mean[0].ravel() - ref)[det].max(initial=0)
        assert err <= 1e-14 * cond * (1 + np.abs(ref).max()), (err, cond)
        node_det = det.reshape(T + 1, n).all(1)
        assert np.array_equal(informed[0], node_det), (informed[0], node_det)
    assert checked > 50


def test_upper_inverse_against_a_dense_solve_with_a_row_without_information():
    """R^-1 of a batch (2, 3, 4, 4) of upper-triangular factors, pivots from 1e-6 to 1e6: R R^-1 = I to
    rounding; a zero row is taken as the identity's row (its direction carries no information)."""
    rng = np.random.default_rng(3)
    R = np.triu(rng.normal(size=(2, 3, 4, 4))) + 3.0 * np.eye(4)
    R *= np.logspace(-6, 6, 4)[:, None]
    inv = upper_inverse(R)
    np.testing.assert_allclose(R @ inv, np.broadcast_to(np.eye(4), R.shape), atol=1e-9)
    R[1, 2, 1, :] = 0.0
    inv = upper_inverse(R)
    Rs = R[1, 2].copy()
    Rs[1, 1] = 1.0
    np.testing.assert_allclose(inv[1, 2], np.linalg.solve(Rs, np.eye(4)), rtol=1e-12, atol=1e-12)
