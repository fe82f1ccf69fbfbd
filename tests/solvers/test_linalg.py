"""Batched eliminations and scatter-adds against dense NumPy references."""

import numpy as np
import pytest

from unigbp_bench.solvers.linalg import add_at, eliminate, psd_solve


def random_spd(rng, F, D, rank=None):
    A = rng.normal(size=(F, D, rank or D))
    return A @ np.swapaxes(A, 1, 2) + (0 if rank else 0.1 * np.eye(D))


@pytest.mark.parametrize("n_elim", [1, 2, 3])
def test_eliminate_is_the_schur_complement(n_elim):
    rng = np.random.default_rng(0)
    M, h = random_spd(rng, 6, 5), rng.normal(size=(6, 5))
    S, s = eliminate(M, h, n_elim)
    e, k = slice(0, n_elim), slice(n_elim, None)
    for f in range(6):
        Mee_inv_Mek = np.linalg.solve(M[f, e, e], M[f, e, k])
        assert np.allclose(S[f], M[f, k, k] - M[f, k, e] @ Mee_inv_Mek, atol=1e-12)
        assert np.allclose(s[f], h[f, k] - M[f, k, e] @ np.linalg.solve(M[f, e, e], h[f, e]), atol=1e-12)


def test_eliminate_treats_an_uninformed_pivot_as_zero():
    """A coordinate with no information (zero row and column) passes nothing on: the pseudo-inverse."""
    M = np.zeros((1, 3, 3))
    M[0, 1:, 1:] = [[2.0, 0.5], [0.5, 1.0]]
    h = np.array([[0.0, 1.0, 2.0]])
    S, s = eliminate(M, h, 1)
    assert np.array_equal(S[0], M[0, 1:, 1:]) and np.array_equal(s[0], h[0, 1:])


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
