"""The reduced graph: leaves absorbed (their means and covariances recovered from the conditional) and
its one mutation, ``set_prior``, against a graph built with that prior from the start."""

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.graph import Graph
from unigbp_bench.solvers import GBP


def max_dev(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def chain_graph(x0_prior, u_priors, T=4, n=2):
    """One robot, x_{k+1} = A x_k + B u_k with the leaves u_k; priors (W, b) on x_0 and on each u_k."""
    g = Graph()
    x = [g.add_variable(0, "x", k, n) for k in range(T + 1)]
    u = [g.add_variable(0, "u", k, 1) for k in range(T)]
    W0, b0 = x0_prior
    g.add_batch(fac.LinearTemplate("prior", ("x",), (np.eye(n),)), [x[0]], W0[None], b=b0[None])
    A, B = np.array([[1.0, 0.1], [0.0, 1.0]]), np.array([[0.005], [0.1]])
    dyn = fac.LinearTemplate("dyn", ("x", "u", "x"), (A, B, -np.eye(n)))
    g.add_batch(dyn, [(x[k], u[k], x[k + 1]) for k in range(T)], 50 * np.eye(n), b=np.zeros((T, n)))
    Wu = np.array([w for w, _ in u_priors]).reshape(T, 1, 1)
    bu = np.array([b for _, b in u_priors]).reshape(T, 1)
    g.add_batch(fac.LinearTemplate("effort", ("u",), (np.eye(1),)), u, Wu, b=bu)
    return g, x, u


def dense(g):
    H, rhs = g.linearised_system(np.zeros_like(g.init))
    return np.linalg.solve(H, rhs), np.linalg.inv(H)


def test_leaves_are_absorbed_and_recovered_exactly():
    g, x, u = chain_graph((np.eye(2), np.array([1.0, -1.0])), [(1.0, 0.5)] * 4)
    eng = GBP(g)
    assert eng.is_leaf[u].all() and not eng.is_leaf[x].any()
    exact, S = dense(g)
    sol = eng.solve(tol=1e-13)
    o = g.offsets
    assert max_dev(sol.values, exact) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in u) < 1e-12


def test_set_prior_equals_a_graph_built_with_that_prior():
    """A new prior on x_0 and on the leaf u_1 (canonical form: Lambda = W, eta = W b)."""
    old_u = [(1.0, 0.5)] * 4
    g, x, u = chain_graph((np.eye(2), np.array([1.0, -1.0])), old_u)
    W0, b0 = np.array([[3.0, 0.5], [0.5, 2.0]]), np.array([0.2, 0.7])
    new_u = [old_u[0], (4.0, -2.0), *old_u[2:]]
    target, _, _ = chain_graph((W0, b0), new_u)
    exact, S = dense(target)
    eng = GBP(g)
    eng.solve(tol=1e-13)
    eng.set_prior([x[0]], W0[None], (W0 @ b0)[None])
    eng.set_prior([u[1]], np.array([[[4.0]]]), np.array([[4.0 * -2.0]]))
    sol = eng.solve(tol=1e-13)
    o = target.offsets
    assert sol.converged and max_dev(sol.values, exact) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12
    assert max_dev(sol.values, dense(g)[0]) > 1e-3, "the new prior must move the answer, or nothing is tested"


def test_covariance_of_leaves_and_states_is_the_dense_marginal():
    """GBP.covariance answers for leaves (u, from their conditional) as for states, the dense inverse's blocks."""
    g, x, u = chain_graph((np.eye(2), np.array([1.0, -1.0])), [(1.0, 0.5), (2.0, 0.0), (0.5, 1.0), (1.0, -0.5)])
    _, S = dense(g)
    o = g.offsets
    eng = GBP(g)
    eng.solve(tol=1e-13, covariances=False)
    for ids in (u, [u[2], u[0]], x):
        got = eng.covariance(ids)
        want = np.array([S[o[v]:o[v + 1], o[v]:o[v + 1]] for v in ids])
        assert max_dev(got, want) < 1e-12, ids


def test_refresh_reabsorbs_only_the_factors_whose_numbers_changed():
    """After a refresh with one leaf prior changed, the unchanged absorbed factors keep their rows (the
    same objects) and the engine solves as a new one built on the changed graph: the dense answer."""
    g, x, u = chain_graph((np.eye(2), np.array([1.0, -1.0])), [(1.0, 0.5)] * 4)
    eng = GBP(g)
    eng.solve(tol=1e-13)
    dyn, effort = eng.reduced.absorbed[0], g.batches[2]
    before = dyn.rows
    eng.refresh()  # nothing changed: nothing absorbed again
    assert dyn.rows is before
    effort.params["b"] = np.array([[0.5], [-3.0], [0.5], [0.5]])  # the leaf u_1's prior moves
    eng.refresh()
    assert dyn.rows is not before, "the leaf prior changed: the dynamics must absorb it again"
    sol = eng.solve(tol=1e-13)
    exact, S = dense(g)
    o = g.offsets
    assert sol.converged and max_dev(sol.values, exact) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12
    assert max_dev(sol.values, GBP(chain_graph((np.eye(2), np.array([1.0, -1.0])), [(1.0, 0.5)] * 4)[0])
                   .solve(tol=1e-13).values) > 1e-3, "the new prior must move the answer, or nothing is tested"


def test_same_rows_at_compares_the_hinges_rows_and_skips_silent_ones():
    """exp3's two robots on crossing lines (hinges at every step): linearised where they are apart, the rows
    at another point apart are the same (no row computed there); at a point where they meet they are not.
    Linearised where they meet, the rows there are the same and a point apart is not: the dense check."""
    import unigbp_bench as ub

    spec = ub.load_spec("exp3")
    g = ub.compile_spec(spec, horizon=10)
    engine = GBP(g, schedule="cluster")
    r = engine.reduced
    apart = r.padded(np.asarray(g.init, dtype=float))
    meet = apart.copy()  # robot 1's positions 0.14 m from robot 0's at every step
    for k in range(11):
        meet[g.id(1, "x", k), :2] = apart[g.id(0, "x", k), :2] + 0.1
    engine.relinearise_at(apart)
    (eb,) = r.nonlinear_batches()
    assert eb.silent().all()
    r.last_rows = None
    assert r.same_rows_at(apart + 1e-3) and r.last_rows is None  # silent at both points: no rows computed
    assert not r.same_rows_at(meet)
    engine.relinearise_at(meet)
    assert not eb.silent().all() and r.same_rows_at(meet) and not r.same_rows_at(apart)


def test_refresh_reads_precisions_written_in_place_and_replaced():
    """refresh keeps what it can between calls (the rows of unchanged batches, the unary kernels' inputs);
    a precision written into a writable W in place (the x_0 prior's) and one replaced (the dynamics') are
    both read again: the marginals are those of the dense solve of the changed graph."""
    g, x, u = chain_graph((np.eye(2), np.array([1.0, -1.0])), [(1.0, 0.5)] * 4)
    eng = GBP(g)
    first = eng.solve(tol=1e-13).cov[x[-1]].copy()
    prior, dyn = g.batches[0], g.batches[1]
    prior.W = np.asfortranarray(np.array(prior.W))  # writable, and not C-contiguous: the kernel takes a copy
    eng.refresh()
    prior.W[0] = [[40.0, 3.0], [3.0, 9.0]]  # in place
    dyn.W = np.broadcast_to(5.0 * np.eye(2), dyn.W.shape)  # replaced
    eng.refresh()
    sol = eng.solve(tol=1e-13)
    exact, S = dense(g)
    o = g.offsets
    assert sol.converged and max_dev(sol.values, exact) < 1e-12
    assert max(max_dev(sol.cov[v], S[o[v]:o[v + 1], o[v]:o[v + 1]]) for v in range(g.n_variables)) < 1e-12
    assert max_dev(sol.cov[x[-1]], first) > 1e-2, "the new precisions must move the answer, or nothing is tested"
