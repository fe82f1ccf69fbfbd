"""The graph IR (unigbp_bench.graph.ir) against hand counts and dense references."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph


def _chain(k=3, d=2):
    """Variables x_0..x_{k-1} of dimension d with a prior on x_0 and a difference factor between neighbours."""
    g = Graph()
    ids = [g.add_variable(0, "x", s, d, init=np.arange(d) + 10 * s) for s in range(k)]
    g.add_batch(fac.start(d), [ids[0]], np.eye(d), b=np.ones((1, d)))
    diff = fac.LinearTemplate("diff", ("x", "x"), (-np.eye(d), np.eye(d)))
    g.add_batch(diff, np.column_stack([ids[:-1], ids[1:]]), 4.0 * np.eye(d), b=np.full((k - 1, d), 0.5))
    return g, ids, diff


def test_ids_follow_added_variables_and_a_replaced_layout():
    """``ids`` is remembered per (kind, steps) for a receding window's calls at every step: a variable added
    afterwards, or a layout with other steps, gives the ids found again; a caller's copy can be written."""
    import dataclasses

    from unigbp_bench.graph.ir import Layout

    g, ids, _ = _chain(3)
    g.layout = Layout.of(g)
    np.testing.assert_array_equal(g.ids("x"), [ids])
    got = g.ids("x", [1, 2])
    got[:] = -7  # the caller's own copy: the remembered ids stay
    np.testing.assert_array_equal(g.ids("x", [1, 2]), [ids[1:]])
    g.layout = dataclasses.replace(g.layout, steps={"x": (0, 1)})
    np.testing.assert_array_equal(g.ids("x"), [ids[:2]])
    g.layout = None
    x3 = g.add_variable(0, "x", 3, 2)
    np.testing.assert_array_equal(g.ids("x"), [[*ids, x3]])
    np.testing.assert_array_equal(g.ids("x", [3]), [[x3]])


def test_add_variable_ids_offsets_and_init():
    g = Graph()
    assert g.add_variable(0, "x", 0, 4, init=[1, 2, 3, 4]) == 0
    assert g.add_variable(0, "u", 0, 2) == 1
    assert g.add_variable(1, "x", 0, 4) == 2
    assert g.n_variables == 3 and g.id(1, "x", 0) == 2 and g.has(0, "u", 0) and not g.has(0, "u", 1)
    np.testing.assert_array_equal(g.offsets, [0, 4, 6, 10])
    np.testing.assert_array_equal(g.init, [1, 2, 3, 4, 0, 0, 0, 0, 0, 0])
    with pytest.raises(ValueError, match="exists already"):
        g.add_variable(0, "x", 0, 4)


def test_add_batch_checks_dimensions_and_broadcasts_w():
    g, ids, diff = _chain(k=4)
    b = g.batches[1]
    assert len(b) == 3 and b.W.shape == (3, 2, 2) and np.all(b.W == 4.0 * np.eye(2))
    assert g.n_factors == 4
    g.add_variable(0, "u", 0, 3)
    with pytest.raises(ValueError, match="do not match"):
        g.add_batch(diff, [[ids[0], 4]], np.eye(2), b=np.zeros((1, 2)))
    g.add_batch(diff, np.zeros((0, 2), int), np.eye(2), b=np.zeros((0, 2)))
    assert len(g.batches) == 2, "an empty batch is not added"
    with pytest.raises(ValueError, match="factor 1 lists one variable twice"):
        g.add_batch(diff, [[ids[0], ids[1]], [ids[2], ids[2]]], np.eye(2), b=np.zeros((2, 2)))
    assert len(g.batches) == 2


def test_gather_and_block():
    g = Graph()
    for s, d in enumerate([2, 3, 2, 3]):
        g.add_variable(0, "x", s, d)
    values = np.arange(10.0)
    np.testing.assert_array_equal(g.gather(values, np.array([2, 0])), [[5.0, 6.0], [0.0, 1.0]])
    np.testing.assert_array_equal(g.gather(values, np.array([3, 1])), [[7.0, 8, 9], [2, 3, 4]])
    np.testing.assert_array_equal(g.block(values, 1), [2.0, 3, 4])


@pytest.mark.parametrize("threshold", [0, 10**9])
def test_gather_by_index_and_by_window_agree_with_slicing(threshold, monkeypatch):
    """Either way of gathering (direct indexing below GATHER_BY_INDEX values, a sliding-window view above it)
    gives each variable's values as its own slice does, for mixed dimensions and repeated ids."""
    from unigbp_bench.graph import ir

    monkeypatch.setattr(ir, "GATHER_BY_INDEX", threshold)
    rng = np.random.default_rng(4)
    g = Graph()
    dims = rng.choice([2, 3, 4], size=300)
    for s, d in enumerate(dims):
        g.add_variable(0, "x", s, int(d))
    values = rng.normal(size=int(dims.sum()))
    ids = np.flatnonzero(dims == 4)
    ids = rng.choice(ids, size=400)  # repeated and unordered
    np.testing.assert_array_equal(g.gather(values, ids), np.stack([g.block(values, int(i)) for i in ids]))


def test_is_tree_on_a_chain_and_a_loop():
    g, ids, diff = _chain(k=4)
    assert g.is_tree()
    g.add_batch(diff, [[ids[3], ids[0]]], np.eye(2), b=np.zeros((1, 2)))
    assert not g.is_tree()
    g2, ids2, diff2 = _chain(k=3)
    g2.add_batch(diff2, [[ids2[0], ids2[1]]], np.eye(2), b=np.zeros((1, 2)))  # a second factor on one pair
    assert not g2.is_tree()
    assert ub.compile_spec(ub.load_spec("exp1")).is_tree() and not ub.compile_spec(ub.load_spec("exp3")).is_tree()


def test_linearised_system_and_energy_by_hand():
    g, ids, _ = _chain(k=3, d=1)
    # rho_0 = x0 - 1 (W 1); rho_k = x_{k+1} - x_k - 0.5 (W 4)
    J = np.array([[1.0, 0, 0], [-1, 1, 0], [0, -1, 1]])
    W = np.diag([1.0, 4, 4])
    c = np.array([1.0, 0.5, 0.5])
    x = np.array([0.3, -0.2, 2.0])
    H, rhs = g.linearised_system(x)
    rho = J @ x - c
    np.testing.assert_allclose(H, J.T @ W @ J)
    np.testing.assert_allclose(rhs, -J.T @ W @ rho)
    assert g.energy(x) == pytest.approx(0.5 * rho @ W @ rho, rel=1e-15)
    # the Gauss-Newton step of a linear graph lands on the dense least-squares solution
    np.testing.assert_allclose(x + np.linalg.solve(H, rhs), np.linalg.solve(J.T @ W @ J, J.T @ W @ c))


def test_linearised_freezes_the_hinge_at_the_point():
    spec = ub.load_spec("exp3")
    g = ub.compile_spec(spec, horizon=20)
    rng = np.random.default_rng(0)
    v0 = g.init + 0.3 * rng.normal(size=g.init.shape)
    lin = g.linearised(v0)
    assert [b.name for b in lin.batches] == [b.name if b.template.linear else f"{b.name}_linearised"
                                            for b in g.batches]
    assert all(b.template.linear for b in lin.batches)
    assert lin.energy(v0) == pytest.approx(g.energy(v0), rel=1e-12)
    H, rhs = g.linearised_system(v0)
    H_lin, rhs_lin = lin.linearised_system(v0)
    np.testing.assert_allclose(H_lin, H, rtol=1e-12, atol=1e-9)
    np.testing.assert_allclose(rhs_lin, rhs, rtol=1e-12, atol=1e-9)


def test_copy_owns_its_variables_and_factors():
    """A copy solves to the same answer; adding a variable or rewriting a batch of it leaves the original as it was."""
    g = ub.compile_spec(ub.load_spec("exp1"), horizon=8)
    c = g.copy()
    assert c.n_variables == g.n_variables and [b.name for b in c.batches] == [b.name for b in g.batches]
    np.testing.assert_array_equal(c.init, g.init)
    H, rhs = g.linearised_system()
    Hc, rhsc = c.linearised_system()
    np.testing.assert_array_equal(Hc, H)
    np.testing.assert_array_equal(rhsc, rhs)
    c.add_variable(5, "x", 0, 4)
    c.batches[0].params["b"][:] += 1.0
    c.batches[0].W = 2.0 * c.batches[0].W
    assert g.n_variables == c.n_variables - 1 and not g.has(5, "x", 0)
    H2, rhs2 = g.linearised_system()
    np.testing.assert_array_equal(H2, H)
    np.testing.assert_array_equal(rhs2, rhs)
    bare = g.copy(batches=False)
    assert bare.n_factors == 0 and bare.n_variables == g.n_variables and bare.layout is g.layout
