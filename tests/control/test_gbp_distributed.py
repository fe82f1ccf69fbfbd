"""The distributed GBP controller: the Kalman filter it carries (T1), and the network's counters."""

import dataclasses

import numpy as np

from unigbp_bench.control import LoopSettings, kalman_replay, n_steps, run_controller
from unigbp_bench.settings import CommsSettings
from unigbp_bench.spec import load_spec


def test_distributed_gbp_carries_the_kalman_filter():
    spec = dataclasses.replace(load_spec("exp3"), duration=2.0)
    s = LoopSettings(window=12, iters=3, schedule="robots", comms=CommsSettings(radius=10.0))
    run = run_controller(spec, "gbp", s, seed=0)
    assert np.abs(run.x_filt - kalman_replay(spec, run.u, run.z)).max() < 1e-10


def test_the_run_records_each_steps_counters():
    """One row per control step (the last one too) and robot; with two robots in range each has one
    neighbour and sends and receives external messages; out of range neither does."""
    spec = dataclasses.replace(load_spec("exp3"), duration=0.5)
    K = n_steps(spec)
    for radius, neighbours in ((100.0, 1), (0.0, 0)):
        s = LoopSettings(window=6, iters=2, comms=CommsSettings(radius=radius))
        c = run_controller(spec, "gbp", s, seed=0).comms
        assert list(c) == ["messages_external", "bytes_external", "messages_external_received",
                           "messages_internal", "neighbours", "blackout"]
        assert all(v.shape == (K + 1, 2) for v in c.values())
        assert np.all(c["neighbours"] == neighbours) and not c["blackout"].any()
        assert np.all((c["messages_external"] > 0) == bool(neighbours))
        assert np.all((c["messages_external_received"] > 0) == bool(neighbours))
        assert np.all(c["messages_internal"] > 0)


def test_shifted_in_place_it_is_the_centralised_robots_schedule():
    """Unlimited radius, an ideal network: the neighbours never change, so the window shifts in place
    every step, and the distributed messages are the centralised robots schedule's, step for step."""
    spec = dataclasses.replace(load_spec("exp3"), duration=1.0)
    dist = run_controller(spec, "gbp", LoopSettings(window=8, iters=3, schedule="robots",
                                                    comms=CommsSettings(radius=float("inf"))), seed=0)
    cent = run_controller(spec, "gbp", LoopSettings(window=8, iters=3, schedule="robots"), seed=0)
    assert np.abs(dist.u - cent.u).max() < 1e-9 and np.abs(dist.plan - cent.plan).max() < 1e-9


def test_gapped_windows_add_and_remove_hinges_as_neighbours_change():
    """gbpplanner's formulation (gaps: no shift), robots coming into range mid-run: each step's window
    has the hinges of the pairs in range now, and converged distributed GBP applies the inputs of the
    exact MAP of the same windows (GTSAM)."""
    from unigbp_bench.studies.verify.claims import GBP_SWAP

    spec = dataclasses.replace(GBP_SWAP, duration=4.0)
    s = LoopSettings(window=40, tol=1e-10, max_iters=3000, comms=CommsSettings(radius=2.5))
    dist = run_controller(spec, "gbp", s, seed=0)
    exact = run_controller(spec, "exact", s, seed=0)
    assert set(np.unique(dist.comms["neighbours"])) == {0, 1}
    assert np.abs(dist.u - exact.u).max() < 1e-4
