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
    """The joint is made again when the rows change: relinearised where other hinges are in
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


def _full_rows_twin(eng, eb):
    """A batch with eb's layout and every factor's rows by the generic linearisation (no compact rows)."""
    from unigbp_bench.graph.rows import whitened_rows
    from unigbp_bench.solvers.gbp.batches import MessageBatch

    twin = MessageBatch(eb.index, eb.ids, eb.slots, eb.linear, eb.dims, eb.real, eb.perms, eb.others, eb.offs)
    twin.set_rows(*whitened_rows(eng.graph, eng.graph.batches[eb.index], eng.reduced.flat(eng.lin_point)))
    return twin


def test_compact_rows_are_every_factors_rows():
    """A hinge batch relinearised by the compiled path keeps the rows of the hinges in contact alone; its
    every-factor rows, silence, rows of a selection and padded joint of a selection equal those of the same
    batch linearised generically (every factor's rows; right-hand sides to rounding)."""
    eng, eb = _hinge_batch()
    A, c, live = eb.rows
    assert live is not None and 0 < live.size < len(eb.ids) and len(A) == live.size
    twin = _full_rows_twin(eng, eb)
    np.testing.assert_array_equal(eb.silent(), twin.silent())
    np.testing.assert_array_equal(eb.A, twin.A)
    np.testing.assert_allclose(eb.c, twin.c, rtol=1e-14, atol=1e-14 * np.abs(twin.c).max())
    sel = np.sort(np.random.default_rng(1).choice(len(eb.ids), size=len(eb.ids) // 2, replace=False))
    for mine, ref in zip(eb.rows_of(sel), (twin.A[sel], twin.c[sel]), strict=True):
        np.testing.assert_allclose(mine, ref, rtol=1e-14, atol=1e-14 * np.abs(twin.c).max())
    Lp, ep = eb.padded(eng.Dv, sel)
    Lt, et = twin.padded(eng.Dv)
    np.testing.assert_array_equal(Lp, Lt[sel])
    np.testing.assert_allclose(ep, et[sel], rtol=1e-13, atol=1e-13 * np.abs(et).max())
    A_live, c_live, ids = eb.live_rows()
    np.testing.assert_array_equal(ids, eb.ids[live])
    np.testing.assert_array_equal(A_live, twin.A[live])


def test_same_rows_compares_compact_with_every_factors_rows():
    """same_rows: compact rows and the same rows of every factor are the same; one hinge moved is not."""
    from unigbp_bench.solvers.gbp.reduced import same_rows

    eng, eb = _hinge_batch()
    A, c, live = eb.rows
    full = (eb.A.copy(), eb.c.copy(), None)
    assert same_rows(full, eb) and same_rows((A, c, live), eb)
    moved = full[0].copy()
    moved[live[0], 0, 0] += 1e-12
    assert not same_rows((moved, full[1], None), eb)


def test_the_state_follows_which_hinges_hold_a_message():
    """MessageState.holding, kept by the sends of a distributed solve, equals a fresh scan of the message
    arrays after every iteration, and the beliefs summed from it equal those summed over every slot."""
    from unigbp_bench.solvers.distributed import DistributedGBP

    eng, _ = _hinge_batch()
    dist = DistributedGBP(eng.graph)
    dist.relinearise_at(eng.lin_point)  # half the hinges in contact
    st = dist.state
    for _ in range(6):
        dist.solve(max_iters=1, tol=0.0, covariances=False, raise_on_divergence=False)
        for eb in dist.cross:
            if eb.sparse():
                np.testing.assert_array_equal(st.holding(eb), eb.heard(st.msg_lam, st.msg_eta, eb.slots))
    assert any(eb.sparse() and st.holding(eb).any() and not st.holding(eb).all() for eb in dist.cross)
    st.refresh_beliefs()
    lam, eta = dist.prior_lam.copy(), dist.prior_eta.copy()
    for eb in dist.batches:  # every slot, zeros included, in slot order
        for f, p in np.ndindex(eb.slots.shape):
            lam[eb.ids[f, p]] += st.msg_lam[eb.slots[f, p]]
            eta[eb.ids[f, p]] += st.msg_eta[eb.slots[f, p]]
    np.testing.assert_allclose(st.bel_lam, lam, rtol=1e-12, atol=1e-12 * np.abs(lam).max())
    np.testing.assert_allclose(st.bel_eta, eta, rtol=1e-12, atol=1e-12 * np.abs(eta).max())
