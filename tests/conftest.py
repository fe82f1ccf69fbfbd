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


_SWAP_TOML = """
mode = "planning"
collisions = true
[time]
dt = 0.1
horizon = {horizon}
[weights]
Q = [10.0, 10.0, 1.0, 1.0]
R = [1.0, 1.0]
{extra}
[[robots]]
start = [-2.0, 0.05, 0.0, 0.0]
goal = [2.0, 0.05]
[[robots]]
start = [2.0, -0.05, 0.0, 0.0]
goal = [-2.0, -0.05]
"""


@pytest.fixture
def swap_spec(tmp_path):
    """``swap_spec(horizon, extra="")``: a spec file of two robots swapping places with collision
    factors (``extra``: more TOML tables, e.g. ``[comms]``); returns its path."""
    def write(horizon: int, extra: str = ""):
        path = tmp_path / f"swap-{horizon}.toml"
        path.write_text(_SWAP_TOML.format(horizon=horizon, extra=extra))
        return path
    return write
