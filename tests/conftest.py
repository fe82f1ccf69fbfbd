"""Shared fixtures. Tests import the installed package (pytest runs in importlib mode)."""

import numpy as np
import pytest


@pytest.fixture
def rng():
    return np.random.default_rng(12345)


def _dense_gauss_newton(g, x=None, iters=200, tol=1e-11):
    """Gauss-Newton on the dense normal equations with backtracking on the graph's own energy, from
    ``x`` (default: the graph's initial values): a reference minimiser that shares no code with
    either solver. Raises AssertionError when it does not converge."""
    x = g.init.copy() if x is None else np.array(x, dtype=np.float64)
    for _ in range(iters):
        H, rhs = g.linearised_system(x)
        step = np.linalg.solve(H, rhs)
        e0, a = g.energy(x), 1.0
        while g.energy(x + a * step) > e0 and a > 1e-3:
            a /= 2
        x = x + a * step
        if np.max(np.abs(a * step)) < tol:
            return x
    raise AssertionError("dense Gauss-Newton did not converge")


@pytest.fixture
def dense_gauss_newton():
    """The dense Gauss-Newton reference minimiser (see ``_dense_gauss_newton``)."""
    return _dense_gauss_newton
