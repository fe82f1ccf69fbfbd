"""Batched eliminations and scatter-adds against dense NumPy references."""

import numpy as np
import pytest

from unigbp_bench.solvers.linalg import add_at, factor_messages, psd_solve


def random_spd(rng, F, D, rank=None):
    A = rng.normal(size=(F, D, rank or D))
    return A @ np.swapaxes(A, 1, 2) + (0 if rank else 0.1 * np.eye(D))


def _one_factor(rng, k, Dv):
    """One factor on k variables of dimension Dv: its joint, beliefs and old messages, as the kernel takes them."""
    D = k * Dv
    L = random_spd(rng, 1, D)[0]
    e = rng.normal(size=D)
    others = np.array([[o for o in range(k) if o != j] for j in range(k)], dtype=np.int64).reshape(k, k - 1)
    perms = [np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in [*others[j], j]]) for j in range(k)]
    Lp = np.stack([L[np.ix_(p, p)] for p in perms])[None]
    ep = np.stack([e[p] for p in perms])[None]
    bel_lam, bel_eta = random_spd(rng, k, Dv), rng.normal(size=(k, Dv))
    msg_lam, msg_eta = 0.1 * random_spd(rng, k, Dv), rng.normal(size=(k, Dv))
    ids = slots = np.arange(k)[None]
    return L, e, others, Lp, ep, ids, slots, bel_lam, bel_eta, msg_lam, msg_eta


@pytest.mark.parametrize("k,Dv,beta", [(2, 1, 0.0), (2, 3, 0.0), (3, 2, 0.0), (3, 2, 0.4)])
def test_factor_messages_are_the_schur_complements(k, Dv, beta):
    """Message to j = the factor's joint plus the other slots' incoming messages, the others marginalised
    out (dense solve), damped against the old message."""
    rng = np.random.default_rng(10 * k + Dv)
    L, e, others, Lp, ep, ids, slots, bel_lam, bel_eta, msg_lam, msg_eta = _one_factor(rng, k, Dv)
    old_lam, old_eta = msg_lam.copy(), msg_eta.copy()
    factor_messages(Lp, ep, ids, slots, others, bel_lam, bel_eta, msg_lam, msg_eta, beta, 1e-12)
    for j in range(k):
        M, h = L.copy(), e.copy()
        for o in others[j]:
            blk = slice(o * Dv, (o + 1) * Dv)
            M[blk, blk] += bel_lam[o] - old_lam[o]
            h[blk] += bel_eta[o] - old_eta[o]
        jj = slice(j * Dv, (j + 1) * Dv)
        oo = np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in others[j]])
        S = M[jj, jj] - M[jj][:, oo] @ np.linalg.solve(M[np.ix_(oo, oo)], M[oo][:, jj])
        s = h[jj] - M[jj][:, oo] @ np.linalg.solve(M[np.ix_(oo, oo)], h[oo])
        assert np.allclose(msg_lam[j], (1 - beta) * S + beta * old_lam[j], atol=1e-10)
        assert np.allclose(msg_eta[j], (1 - beta) * s + beta * old_eta[j], atol=1e-10)


def test_an_uninformed_pivot_passes_nothing_on():
    """A coordinate with no information (zero row and column) is skipped: the pseudo-inverse."""
    Lp = np.zeros((1, 2, 4, 4))
    Lp[0, :, 3, 3] = 2.0  # the target's own coordinate 1 (the others' coordinates carry nothing)
    ep = np.zeros((1, 2, 4))
    ep[0, :, 3] = 1.0
    others = np.array([[1], [0]])
    zeros = np.zeros((2, 2, 2)), np.zeros((2, 2))
    msg_lam, msg_eta = np.zeros((2, 2, 2)), np.zeros((2, 2))
    factor_messages(Lp, ep, np.arange(2)[None], np.arange(2)[None], others, *zeros, msg_lam, msg_eta, 0.0, 1e-12)
    assert np.array_equal(msg_lam[0], [[0.0, 0.0], [0.0, 2.0]]) and np.array_equal(msg_eta[0], [0.0, 1.0])


def test_psd_solve_flags_informed_and_indefinite():
    rng = np.random.default_rng(1)
    M = random_spd(rng, 3, 4)
    h = rng.normal(size=(3, 4))
    M[1] = random_spd(rng, 1, 4, rank=2)[0]  # singular: not informed
    M[2] = -M[2]  # negative definite: indefinite
    x, informed, indefinite = psd_solve(M, h)
    assert np.allclose(x[0], np.linalg.solve(M[0], h[0]), atol=1e-12)
    assert informed.tolist() == [True, False, False]
    assert indefinite.tolist() == [False, False, True]


@pytest.mark.parametrize("ids", [[3, 0, 2], [1, 1, 4, 1, 0]])
def test_add_at_equals_numpy_add_at(ids):
    rng = np.random.default_rng(2)
    values = rng.normal(size=(len(ids), 2, 2))
    target = rng.normal(size=(6, 2, 2))
    expected = target.copy()
    np.add.at(expected, ids, values)
    add_at(target, np.array(ids), values)
    assert np.allclose(target, expected, atol=1e-15)
