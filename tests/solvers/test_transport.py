"""The transport: blackouts, drops, delays and the counters, by hand on a few messages."""

import numpy as np

from unigbp_bench.settings import CommsSettings
from unigbp_bench.solvers.transport import Transport, message_bytes


def one_message(tr, link="f", kind="v2f"):
    """Robot 1 sends robot 0 one 4-dimensional message on ``link``."""
    up = np.array([True])
    tr.send(link, kind, up & tr.up(np.array([1]), np.array([0])), np.ones((1, 4)), np.eye(4)[None],
            sender=np.array([1]), receiver=np.array([0]), nbytes=message_bytes(np.array([4])))


def test_a_message_arrives_after_the_delay_and_is_counted_once():
    tr = Transport(CommsSettings(delay=2), n_robots=2)
    one_message(tr)
    nbytes = message_bytes(np.array([4]))
    for _ in range(2):  # exchanges 0 and 1: still in flight
        assert tr.deliver("f", "v2f", np.array([0]), nbytes) == []
        tr.end_exchange()
    (mask, eta, lam), = tr.deliver("f", "v2f", np.array([0]), nbytes)
    assert mask.tolist() == [True] and np.array_equal(eta, np.ones((1, 4))) and np.array_equal(lam[0], np.eye(4))
    assert tr.deliver("f", "v2f", np.array([0]), nbytes) == []  # delivered once
    tr.end_step()
    rep = tr.report(np.array([1, 1]))
    assert rep["messages_external"].tolist() == [0, 1] and rep["messages_external_received"].tolist() == [1, 0]
    assert rep["bytes_external"].tolist() == [0, 112] and rep["pair_messages"].tolist() == [[0, 0], [1, 0]]
    assert rep["steps"] == 1 and rep["exchanges"] == 2


def test_a_dropped_message_is_sent_but_never_received():
    tr = Transport(CommsSettings(drop_probability=1.0 - 1e-12), n_robots=2)
    one_message(tr)
    assert tr.deliver("f", "v2f", np.array([0]), message_bytes(np.array([4])))[0][0].tolist() == [False]
    tr.end_step()
    rep = tr.report(np.array([1, 1]))
    assert rep["total_messages_external"] == 1 and rep["total_messages_external_received"] == 0


def test_blackouts_are_round_gamma_r_robots_drawn_by_the_seed():
    a, b = (Transport(CommsSettings(failure_rate=0.25, seed=7), n_robots=10) for _ in range(2))
    assert a.blackout.sum() == 3 and np.array_equal(a.blackout, b.blackout)  # round(2.5) half up
    off = int(np.flatnonzero(a.blackout)[0])
    on = int(np.flatnonzero(~a.blackout)[0])
    assert not a.up(np.array([off]), np.array([on]))[0] and a.up(np.array([on]), np.array([on]))[0]
    full = Transport(CommsSettings(failure_rate=1.0), n_robots=2)
    one_message(full)  # nothing is sent on a blacked-out link
    full.end_step()
    assert full.report(np.array([1, 1]))["total_messages_external"] == 0
