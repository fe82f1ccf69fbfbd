"""Chain systems: chain factors whose slot order is the reverse of the node order (swapped placements),
mixed dimensions and loops through the robots, against the dense normal equations."""

import numpy as np
import pytest

from unigbp_bench.solvers import GBP, solve_gbp


def max_dev(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


@pytest.mark.parametrize("robots,schedule", [(1, "sweep"), (1, "cluster"), (2, "cluster"), (3, "cluster")])
def test_reversed_slot_order_chains_give_exact_means_and_covariances(robots, schedule, reversed_order_graph):
    """Means and every marginal covariance (the leaves' through the pairwise chain belief,
    ChainSystem.pair_covariance, with swapped slots) against the dense normal equations; exact in one
    pass (tree, or cluster)."""
    g = reversed_order_graph(robots)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    S, o = np.linalg.inv(H), g.offsets
    sol = solve_gbp(g, schedule=schedule, tol=1e-13)
    assert sol.converged and sol.iterations == 1
    assert max_dev(sol.values, np.linalg.solve(H, rhs)) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12


def test_reversed_slot_order_loopy_means(reversed_order_graph):
    """Loopy (3 robots): sweep and flood reach the dense means."""
    g = reversed_order_graph(3)
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    exact = np.linalg.solve(H, rhs)
    for schedule in ("sweep", "flood"):
        sol = GBP(g).solve(schedule=schedule, tol=1e-13, max_iters=3000, covariances=False)
        assert sol.converged and sol.residual < 1e-8
        assert max_dev(sol.values, exact) < 1e-10, schedule
