"""The energy evaluator: the gradient against central differences of the energy, the residual as
first-order optimality."""

import numpy as np

import unigbp_bench as ub
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import GBP


def energy_differences(e: GBP, x: np.ndarray, h: float) -> np.ndarray:
    """Central differences of the engine's energy at padded values x, on its active coordinates."""
    fd = np.zeros_like(x)
    for v, i in zip(*np.nonzero(e.active), strict=True):
        step = np.zeros_like(x)
        step[v, i] = h
        fd[v, i] = (e.energy(x + step) - e.energy(x - step)) / (2 * h)
    return fd

def test_the_gradient_is_the_energys_derivative():
    """The compiled gradient against central differences of the energy (quadratic: exact up to rounding)."""
    g = ub.compile_spec(random_spec(np.random.default_rng(4), robots=2, mode="planning", horizon=6))
    e = GBP(g)
    x = np.where(e.active, np.random.default_rng(1).normal(size=e.means.shape), 0.0)
    grad, size = e.gradient(x)
    fd = energy_differences(e, x, 1e-3)
    assert np.abs(grad - fd).max() < 1e-6 * (1 + np.abs(fd).max())
    assert np.all(size >= np.abs(grad) - 1e-12) and np.all(size[e.active] > 0)

def test_the_residual_is_first_order_optimality():
    """At the exact MAP the residual is rounding-sized; moved off it by eps, it grows like eps."""
    g = ub.compile_spec(random_spec(np.random.default_rng(2), robots=2, mode="planning", horizon=10))
    e = GBP(g)
    e.solve(covariances=False)
    assert e.residual() < 1e-13
    e.means[e.active] += 1e-4
    assert 1e-8 < e.residual() < 1e-2



def test_the_gradient_with_swapped_slots_and_padding(reversed_order_graph):
    """The gradient on a loopy graph with leaves absorbed, swapped slots and padding equals central
    differences of the energy."""
    g = reversed_order_graph(3)
    e = GBP(g)
    x = np.where(e.active, np.random.default_rng(2).normal(size=e.means.shape), 0.0)
    grad, size = e.gradient(x)
    fd = energy_differences(e, x, 1e-4)
    assert np.abs(grad - fd).max() < 1e-7 * (1 + np.abs(fd).max())
    assert np.all(grad[~e.active] == 0.0) and np.all(size >= np.abs(grad))


def test_the_line_searchs_change_is_the_energy_difference():
    """``Energy.change`` (hinges that stay out of contact along the step left out) against the energy's
    difference computed directly, on a planning graph with hinges in and out of contact."""
    from unigbp_bench.graph import compile_spec

    spec = random_spec(np.random.default_rng(5), robots=3, mode="planning", horizon=8)
    e = GBP(compile_spec(spec, collisions=True))
    rng = np.random.default_rng(0)
    x = np.where(e.active, rng.normal(scale=1.0, size=e.means.shape), 0.0)  # robots within reach of each other
    step = np.where(e.active, rng.normal(scale=0.3, size=e.means.shape), 0.0)
    (eb,) = [eb for eb in e.reduced.batches if not eb.linear]
    b = e.graph.batches[eb.index]
    xs, ss = eb.split(eb.slot_values(x)), eb.split(eb.slot_values(step))
    silent = b.template.silent_along(xs, ss, b.params)
    assert 0 < silent.sum() < len(b) and np.any(b.template.residual(xs, b.params) > 0)  # both kinds
    change = e.energy_of.change(x, step)
    for alpha in (1.0, 0.5, 0.125, 1e-3):
        direct = e.energy(x + alpha * step) - e.energy(x)
        assert abs(change(alpha) - direct) <= 1e-9 * (1.0 + abs(e.energy(x)))
