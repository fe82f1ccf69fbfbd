"""Graphs shared by the engine's tests."""

import numpy as np
import pytest

from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph


def _reversed_order_graph(robots, seed=3):
    """Hand-built: 2-D states, dynamics written (x_{k+1}, u_k, x_k) with the 1-D leaf u in the middle,
    a rank-1 pairwise factor on (x_{k+1}, x_k), and (robots > 1) cross factors (x^1_k, x^0_k) at odd
    steps: chain factors whose slot order is the reverse of the node order, mixed dimensions
    (padding), a loop through the robots."""
    rng = np.random.default_rng(seed)

    def spd(d):
        A = rng.normal(size=(d, d))
        return A @ A.T + d * np.eye(d)

    g, n, T = Graph(), 2, 5
    x = [[g.add_variable(r, "x", k, n) for k in range(T + 1)] for r in range(robots)]
    u = [[g.add_variable(r, "u", k, 1) for k in range(T)] for r in range(robots)]
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[r][0] for r in range(robots)], spd(n),
                b=rng.normal(size=(robots, n)))
    dyn = fac.LinearTemplate("dyn", ("x", "u", "x"), (np.eye(n), -rng.normal(size=(n, 1)), -rng.normal(size=(n, n))))
    ids = [(x[r][k + 1], u[r][k], x[r][k]) for r in range(robots) for k in range(T)]
    g.add_batch(dyn, ids, spd(n), b=rng.normal(size=(len(ids), n)))
    g.add_batch(fac.LinearTemplate("effort", ("u",), (np.eye(1),)), [v for ur in u for v in ur], np.array([[2.0]]),
                b=rng.normal(size=(robots * T, 1)))
    sm = fac.LinearTemplate("sm", ("x", "x"), (np.array([[1.0, 0.5]]), np.array([[-1.0, 0.2]])))
    g.add_batch(sm, [(x[r][k + 1], x[r][k]) for r in range(robots) for k in range(T)], np.array([[3.0]]),
                b=rng.normal(size=(robots * T, 1)))
    if robots > 1:
        steps = range(1, T + 1, 2)
        cross = fac.LinearTemplate("cross", ("x", "x"), (np.eye(n), -np.eye(n)))
        g.add_batch(cross, [(x[1][k], x[0][k]) for k in steps], 0.7 * np.eye(n), b=rng.normal(size=(len(steps), n)))
    return g


@pytest.fixture
def reversed_order_graph():
    """The builder ``reversed_order_graph(robots, seed=3)`` (see ``_reversed_order_graph``)."""
    return _reversed_order_graph
