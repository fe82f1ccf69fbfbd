"""Message batches: a hinge batch's joint and messages where some hinges are out of contact, against the
same batch computed factor by factor with nothing skipped."""

import numpy as np

import unigbp_bench as ub
from unigbp_bench.solvers import GBP


def _hinge_batch():
    """exp3's collision batch linearised where some hinges are in contact and some are not, with beliefs
    and messages of a few GBP iterations."""
    spec = ub.load_spec("exp3")
    eng = GBP(ub.compile_spec(spec, horizon=30), schedule="flood")
    eng.solve(max_iters=3, tol=0.0, covariances=False, raise_on_divergence=False)
    x = eng.means.copy()
    ids = eng.graph.ids("x")
    x[ids[1]] = x[ids[0]] + np.array([0.3, 0.0, 0.0, 0.0])  # robot 1 pressed onto robot 0 for every step
    x[ids[1, ::2]] += np.array([5.0, 0.0, 0.0, 0.0])  # and far from it at every other step
    eng.relinearise_at(x)
    eb = next(b for b in eng.batches if not b.linear)
    return eng, eb


def test_joint_of_silent_and_live_hinges_is_their_rows_product():
    eng, eb = _hinge_batch()
    quiet = eb.silent()
    assert quiet.any() and not quiet.all(), "the batch must mix hinges in and out of contact"
    L, e = eb.joint()
    np.testing.assert_array_equal(L, np.swapaxes(eb.A, 1, 2) @ eb.A)
    np.testing.assert_allclose(e, np.einsum("fdk,fd->fk", eb.A, eb.c), rtol=1e-15, atol=0)
    assert not np.any(L[quiet])


def test_joint_after_the_hinges_in_contact_change_is_the_new_rows_product():
    """The joint's arrays are rewritten in place when the rows change: relinearised where other hinges are in
    contact, it equals the new rows' product, with nothing left of the old contacts."""
    eng, eb = _hinge_batch()
    before = eb.silent().copy()
    eb.joint()
    x = eng.means.copy()
    ids = eng.graph.ids("x")
    x[ids[1]] = x[ids[0]] + np.array([0.3, 0.0, 0.0, 0.0])
    x[ids[1, 1::2]] += np.array([5.0, 0.0, 0.0, 0.0])  # the other half of the steps in contact now
    eng.relinearise_at(x)
    quiet = eb.silent()
    assert np.any(before & ~quiet) and np.any(~before & quiet)
    L, e = eb.joint()
    np.testing.assert_array_equal(L, np.swapaxes(eb.A, 1, 2) @ eb.A)
    np.testing.assert_allclose(e, np.einsum("fdk,fd->fk", eb.A, eb.c), rtol=1e-15, atol=0)
    assert not np.any(L[quiet]) and not np.any(e[quiet])


def test_slot_values_are_the_slots_side_by_side():
    """Of every batch of a tracking graph with inputs (slots of 4 and 2 values, padded to 4) and of the hinges."""
    from unigbp_bench import factors as fac
    from unigbp_bench.graph import Graph

    eng, _ = _hinge_batch()
    g = Graph()  # two states of 4 values sharing one input of 2
    xs = [g.add_variable(0, "x", s, 4, init=np.zeros(4)) for s in range(2)]
    u = g.add_variable(0, "u", 0, 2, init=np.zeros(2))
    g.add_batch(fac.start(4), [[x] for x in xs], np.eye(4), b=np.zeros((2, 4)))
    pair = fac.LinearTemplate("pair", ("x", "u"), (np.ones((2, 4)), np.eye(2)))
    g.add_batch(pair, [[x, u] for x in xs], np.eye(2), b=np.zeros((2, 2)))
    diff = fac.LinearTemplate("diff", ("x", "x"), (-np.eye(4), np.eye(4)))  # and a loop: no leaf
    g.add_batch(diff, [xs], np.eye(4), b=np.zeros((1, 4)))
    other = GBP(g)
    for e in (eng, other):
        x = np.random.default_rng(0).normal(size=e.means.shape)
        for eb in e.batches:
            by_hand = np.concatenate([x[eb.ids[:, p], :d] for p, d in enumerate(eb.dims)], axis=1)
            np.testing.assert_array_equal(eb.slot_values(x), by_hand)
    assert any(min(eb.dims) < other.Dv for eb in other.batches)  # a padded slot was covered


def test_send_skips_only_what_would_stay_zero():
    """send() leaves silent factors with zero messages out; every message equals the one computed for all
    factors (``sel`` given, nothing skipped), including a silent factor whose old message is not zero."""
    eng, eb = _hinge_batch()
    st = eng.state
    quiet = np.flatnonzero(eb.silent())
    st.msg_lam[eb.slots[quiet[0]]] = 2.0 * np.eye(eng.Dv)  # a silent hinge that still has a message
    st.msg_eta[eb.slots[quiet[0]]] = 1.0
    args = (st.bel_lam, st.bel_eta)
    skipped = st.msg_lam.copy(), st.msg_eta.copy()
    full = st.msg_lam.copy(), st.msg_eta.copy()
    eb.send(*args, *skipped, damping=0.3)
    eb.send(*args, *full, damping=0.3, sel=np.arange(len(eb.ids)))
    np.testing.assert_array_equal(skipped[0], full[0])
    np.testing.assert_array_equal(skipped[1], full[1])
    assert np.any(full[0][eb.slots[quiet[0]]]) and not np.any(full[0][eb.slots[quiet[1:]]])
