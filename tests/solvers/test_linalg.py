"""Batched eliminations and scatter-adds against dense NumPy references."""

import numpy as np
import pytest

from unigbp_bench.solvers.linalg import (
    add_at,
    add_normal_equations,
    factor_gradient,
    factor_messages,
    gershgorin_bound,
    nonzero_rows,
    prior_gradient,
    psd_solve,
)


def random_spd(rng, F, D, rank=None):
    A = rng.normal(size=(F, D, rank or D))
    return A @ np.swapaxes(A, 1, 2) + (0 if rank else 0.1 * np.eye(D))


def _one_factor(rng, k, Dv):
    """One factor on k variables of dimension Dv: its joint, beliefs and old messages, as the kernel takes them."""
    D = k * Dv
    L = random_spd(rng, 1, D)[0]
    e = rng.normal(size=D)
    others = np.array([[o for o in range(k) if o != j] for j in range(k)], dtype=np.int64).reshape(k, k - 1)
    perms = np.array([np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in [*others[j], j]]) for j in range(k)])
    Lp, ep = L[None], e[None]
    bel_lam, bel_eta = random_spd(rng, k, Dv), rng.normal(size=(k, Dv))
    msg_lam, msg_eta = 0.1 * random_spd(rng, k, Dv), rng.normal(size=(k, Dv))
    ids = slots = np.arange(k)[None]
    return L, e, others, perms, Lp, ep, ids, slots, bel_lam, bel_eta, msg_lam, msg_eta


@pytest.mark.parametrize("k,Dv,beta", [(2, 1, 0.0), (2, 3, 0.0), (3, 2, 0.0), (3, 2, 0.4)])
def test_factor_messages_are_the_schur_complements(k, Dv, beta):
    """Message to j = the factor's joint plus the other slots' incoming messages, the others marginalised
    out (dense solve), damped against the old message."""
    rng = np.random.default_rng(10 * k + Dv)
    L, e, others, perms, Lp, ep, ids, slots, bel_lam, bel_eta, msg_lam, msg_eta = _one_factor(rng, k, Dv)
    old_lam, old_eta = msg_lam.copy(), msg_eta.copy()
    factor_messages(Lp, ep, perms, ids, slots, others, bel_lam, bel_eta, msg_lam, msg_eta, beta, 1e-12)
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
    Lp = np.zeros((1, 4, 4))
    Lp[0, 1, 1] = Lp[0, 3, 3] = 2.0  # each slot's coordinate 1; coordinate 0 carries nothing
    ep = np.zeros((1, 4))
    ep[0, [1, 3]] = 1.0
    others = np.array([[1], [0]])
    perms = np.array([[2, 3, 0, 1], [0, 1, 2, 3]])
    zeros = np.zeros((2, 2, 2)), np.zeros((2, 2))
    msg_lam, msg_eta = np.zeros((2, 2, 2)), np.zeros((2, 2))
    factor_messages(Lp, ep, perms, np.arange(2)[None], np.arange(2)[None], others, *zeros, msg_lam, msg_eta, 0.0,
                    1e-12)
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


@pytest.mark.parametrize("k,Dv,beta", [(2, 1, 0.3), (2, 3, 0.9), (3, 2, 0.5), (4, 2, 0.2)])
def test_factor_messages_batch_with_repeated_variables(k, Dv, beta):
    """F = 4 factors over 3 variables, ids repeating inside a factor (factor 0: every slot the same
    variable) and across factors: each message is its own factor's documented Schur complement,
    computed from the old messages of that factor only (numpy reference), then damped."""
    rng = np.random.default_rng(7 * k + Dv)
    F, V, D = 4, 3, k * Dv
    others = np.array([[o for o in range(k) if o != j] for j in range(k)]).reshape(k, k - 1)
    perms = np.array([np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in [*others[j], j]]) for j in range(k)])
    Ls, es = random_spd(rng, F, D), rng.normal(size=(F, D))
    Lp, ep = Ls, es
    ids = rng.integers(0, V, size=(F, k))
    ids[0] = 0
    slots = np.arange(F * k).reshape(F, k)
    bel_lam, bel_eta = 3 * random_spd(rng, V, Dv), rng.normal(size=(V, Dv))
    msg_lam, msg_eta = 0.1 * random_spd(rng, F * k, Dv), rng.normal(size=(F * k, Dv))
    old_lam, old_eta = msg_lam.copy(), msg_eta.copy()
    factor_messages(Lp, ep, perms, ids, slots, others, bel_lam, bel_eta, msg_lam, msg_eta, beta, 1e-12)
    for f in range(F):
        for j in range(k):
            M, h = Ls[f].copy(), es[f].copy()
            for o in others[j]:
                blk = slice(o * Dv, (o + 1) * Dv)
                M[blk, blk] += bel_lam[ids[f, o]] - old_lam[slots[f, o]]
                h[blk] += bel_eta[ids[f, o]] - old_eta[slots[f, o]]
            jj = slice(j * Dv, (j + 1) * Dv)
            oo = np.concatenate([np.arange(o * Dv, (o + 1) * Dv) for o in others[j]])
            S = M[jj, jj] - M[jj][:, oo] @ np.linalg.solve(M[np.ix_(oo, oo)], M[oo][:, jj])
            s = h[jj] - M[jj][:, oo] @ np.linalg.solve(M[np.ix_(oo, oo)], h[oo])
            sl = slots[f, j]
            assert np.allclose(msg_lam[sl], (1 - beta) * S + beta * old_lam[sl], atol=1e-12)
            assert np.allclose(msg_eta[sl], (1 - beta) * s + beta * old_eta[sl], atol=1e-12)


def test_factor_gradient_with_broadcast_rows_and_repeated_ids():
    """Slots of dimensions (3, 2, 3) padded to Dv = 3, one broadcast (stride-0) A, repeated ids:
    g and s against a per-factor numpy loop, g against central differences of the energy, and the
    padding coordinates left untouched."""
    rng = np.random.default_rng(5)
    V, Dv, dims, F, d = 5, 3, (3, 2, 3), 7, 4
    offs = np.r_[0, np.cumsum(dims)].astype(np.int64)
    A = np.broadcast_to(rng.normal(size=(1, d, offs[-1])), (F, d, offs[-1]))
    assert A.strides[0] == 0
    c = rng.normal(size=(F, d))
    ids = rng.integers(0, V, size=(F, 3))
    ids[0], ids[1] = [2, 2, 2], [1, 1, 4]
    x = rng.normal(size=(V, Dv))
    g0, s0 = rng.normal(size=(V, Dv)), rng.random((V, Dv))  # it adds to what is there
    g, s = g0.copy(), s0.copy()
    factor_gradient(A, c, ids, offs, x, g, s)
    gr, sr = g0.copy(), s0.copy()

    def xf(xx, f):
        return np.concatenate([xx[ids[f, p], :dims[p]] for p in range(3)])

    for f in range(F):
        r = A[f] @ xf(x, f) - c[f]
        gf, sf = A[f].T @ r, np.abs(A[f]).T @ (np.abs(A[f]) @ np.abs(xf(x, f)) + np.abs(c[f]))
        for p in range(3):
            gr[ids[f, p], :dims[p]] += gf[offs[p]:offs[p + 1]]
            sr[ids[f, p], :dims[p]] += sf[offs[p]:offs[p + 1]]
    assert np.allclose(g, gr, atol=1e-13) and np.allclose(s, sr, atol=1e-12)

    def energy(xx):
        return sum(0.5 * np.sum((A[f] @ xf(xx, f) - c[f]) ** 2) for f in range(F))

    fd = np.zeros_like(x)
    for v in range(V):
        for i in range(Dv):
            e = np.zeros_like(x)
            e[v, i] = 1e-5
            fd[v, i] = (energy(x + e) - energy(x - e)) / 2e-5
    assert np.allclose(g - g0, fd, atol=1e-7)
    used = np.zeros((V, Dv), dtype=bool)
    for f in range(F):
        for p in range(3):
            used[ids[f, p], :dims[p]] = True
    assert np.array_equal(g[~used], g0[~used]) and np.array_equal(s[~used], s0[~used])


def test_prior_gradient_and_normal_equations_against_numpy():
    """add_normal_equations (repeated ids, broadcast J and W, into a view of padded arrays) and
    prior_gradient against numpy; the Gershgorin bound against the eigenvalues."""
    rng = np.random.default_rng(11)
    V, Dv = 4, 3
    lam, eta = np.zeros((V, Dv, Dv)), np.zeros((V, Dv))
    J = np.broadcast_to(rng.normal(size=(1, 2, 2)), (5, 2, 2))
    W = np.broadcast_to(random_spd(rng, 1, 2)[0], (5, 2, 2))
    rhs, ids = rng.normal(size=(5, 2)), np.array([3, 3, 0, 1, 3])
    add_normal_equations(lam[:, :2, :2], eta[:, :2], ids, J, W, rhs)
    le, ee = np.zeros_like(lam), np.zeros_like(eta)
    for f, v in enumerate(ids):
        le[v, :2, :2] += J[f].T @ W[f] @ J[f]
        ee[v, :2] += J[f].T @ W[f] @ rhs[f]
    assert np.allclose(lam, le, atol=1e-13) and np.allclose(eta, ee, atol=1e-13)
    x = rng.normal(size=(V, Dv))
    g, s = np.empty_like(x), np.empty_like(x)
    prior_gradient(lam, eta, x, g, s)
    assert np.allclose(g, np.einsum("vij,vj->vi", lam, x) - eta, atol=1e-13)
    assert np.allclose(s, np.einsum("vij,vj->vi", np.abs(lam), np.abs(x)) + np.abs(eta), atol=1e-13)
    Wr = random_spd(rng, 6, 4)
    assert gershgorin_bound(Wr) >= np.linalg.eigvalsh(Wr).max()
    assert np.isclose(gershgorin_bound(Wr), np.abs(Wr).sum(axis=2).max())


def test_add_at_into_strided_and_fortran_targets():
    rng = np.random.default_rng(4)
    ids = np.array([1, 1, 5, 0, 1])
    T = rng.normal(size=(6, 4, 4))
    vals = np.broadcast_to(rng.normal(size=(1, 3, 3)), (5, 3, 3))
    expected = T.copy()
    np.add.at(expected[:, :3, :3], ids, vals)
    add_at(T[:, :3, :3], ids, vals)
    assert np.array_equal(T, expected)
    T2 = rng.normal(size=(6, 4))
    v2 = rng.normal(size=(5, 2))
    e2 = T2.copy()
    np.add.at(e2[:, 1:3], ids, v2)
    add_at(T2[:, 1:3], ids, v2)
    assert np.array_equal(T2, e2)
    T3 = np.asfortranarray(rng.normal(size=(6, 3, 3)))
    e3 = T3.copy()
    np.add.at(e3, ids, vals)
    add_at(T3, ids, vals)
    assert np.allclose(T3, e3, atol=1e-15)
    add_at(T3, np.array([], dtype=np.int64), vals[:0])  # nothing to add
    assert np.allclose(T3, e3, atol=1e-15)


def test_nonzero_rows_is_numpys_any_over_both_arrays():
    """Rows with a nonzero (tiny, negative, NaN) anywhere in either array; -0.0 counts as zero, as in np.any."""
    rng = np.random.default_rng(0)
    a = np.where(rng.random((200, 2, 4, 4)) < 0.01, rng.standard_normal((200, 2, 4, 4)), 0.0)
    b = np.where(rng.random((200, 2, 4)) < 0.01, rng.standard_normal((200, 2, 4)), 0.0)
    a[0, 1, 3, 3], b[1, 0, 0], a[2, 0, 0, 1], a[3, 0, 0, 0] = 1e-300, -5.0, np.nan, -0.0
    got = nonzero_rows(a.reshape(200, -1), b[:, ::-1].reshape(200, -1))  # a non-contiguous b
    want = np.any(a.reshape(200, -1), axis=1) | np.any(b.reshape(200, -1), axis=1)
    assert got.dtype == bool and got[:3].all() and 0 < got.sum() < 200
    np.testing.assert_array_equal(got, want)


def test_sum_messages_is_add_at_over_the_slots_given():
    """Per variable, the sum of the messages of the slots given (np.add.at), zero messages skipped alike."""
    from unigbp_bench.solvers.linalg import sum_messages

    rng = np.random.default_rng(1)
    S, V, D = 60, 7, 4
    msg_lam, msg_eta = rng.standard_normal((S, D, D)), rng.standard_normal((S, D))
    msg_lam[::3], msg_eta[::3] = 0.0, 0.0  # messages of hinges out of contact
    msg_eta[1::6] = 0.0  # a message with a precision and no information vector still counts
    slots = np.sort(rng.choice(S, 40, replace=False))
    var = rng.integers(0, V, slots.size)
    lam, eta = np.zeros((V, D, D)), np.zeros((V, D))
    sum_messages(slots, var, msg_lam, msg_eta, lam, eta)
    want_lam, want_eta = np.zeros((V, D, D)), np.zeros((V, D))
    np.add.at(want_lam, var, msg_lam[slots])
    np.add.at(want_eta, var, msg_eta[slots])
    np.testing.assert_allclose(lam, want_lam, rtol=0, atol=1e-13)
    np.testing.assert_allclose(eta, want_eta, rtol=0, atol=1e-13)
    assert np.abs(want_lam).max() > 0
