"""Distributed GBP against the centralised engine, GTSAM, single-robot solves and hand counts."""

import dataclasses

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.randspec import random_spec
from unigbp_bench.settings import CommsSettings
from unigbp_bench.solvers import solve_gbp, solve_gtsam
from unigbp_bench.solvers.distributed import DistributedGBP, message_bytes, solve_distributed
from unigbp_bench.spec import parse_spec


def max_dev(a, b):
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def crossing_spec(robots=2, horizon=20, **comms):
    """Robots on crossing lines that meet mid-window (active hinges), exp3 in miniature."""
    doc = {"name": "mini-crossing", "mode": "planning", "collisions": True,
           "time": {"dt": 0.1, "horizon": horizon},
           "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0]}, "robots": []}
    for i in range(robots):
        ang = np.pi * i / robots
        a, b = 3.0 * np.array([np.cos(ang), np.sin(ang)]), -3.0 * np.array([np.cos(ang), np.sin(ang)])
        off = 0.1 * np.array([-np.sin(ang), np.cos(ang)])
        doc["robots"].append({"start": [*(a + off), 0.0, 0.0], "reference": {
            "type": "line", "from": [*(a + off)], "to": [*(b + off)], "duration": horizon * 0.1}})
    if comms:
        doc["comms"] = comms
    return parse_spec(doc, "mini.toml")


def active_hinges(sol):
    col = next(b for b in sol.graph.batches if b.name == "collision")
    h = col.template.residual([sol.graph.gather(sol.values, col.var_ids[:, j]) for j in range(2)], {})
    return int(np.sum(h > 0))


@pytest.mark.parametrize("robots", [2, 3])
def test_ideal_network_equals_central_gbp_and_gtsam(robots):
    spec = crossing_spec(robots)
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False, tol=1e-13, max_iters=500)
    central = solve_gbp(g, schedule="robots", covariances=False, tol=1e-12, max_iters=5000)
    dist, rep = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000)
    assert active_hinges(ref) > 0, "the robots must meet, or the test checks nothing loopy"
    assert dist.converged and central.converged
    assert max_dev(dist.values, central.values) < 1e-12  # the same messages, step for step
    assert max_dev(dist.values, ref.values) < 1e-9
    assert rep["total_messages_external"] > 0


@pytest.mark.parametrize("seed", [0, 1, 2])
def test_ideal_network_equals_central_and_gtsam_on_random_specs(seed):
    """Random planning specs with hinges. The hinge makes the energy non-convex: GBP and GTSAM may stop
    in different local minima, so GTSAM is the reference on the graph with the hinges linearised at its
    solution (a loopy linear graph: one MAP); on the nonlinear graph the distributed run equals the
    central one and satisfies first-order optimality."""
    rng = np.random.default_rng(500 + seed)
    spec = random_spec(rng, robots=2 + seed % 2, mode="planning", horizon=int(rng.integers(6, 15)), collisions=True)
    g_nl = ub.compile_spec(spec)
    dist, _ = solve_distributed(g_nl, covariances=False, tol=1e-12, max_iters=5000)
    central = solve_gbp(g_nl, schedule="robots", covariances=False, tol=1e-12, max_iters=5000)
    assert dist.converged and dist.residual < 1e-8
    assert max_dev(dist.values, central.values) < 1e-12
    g = g_nl.linearised(solve_gtsam(g_nl, spec=spec, covariances=False, tol=1e-13, max_iters=500).values)
    ref = solve_gtsam(g, covariances=False)
    dist, _ = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000)
    assert dist.converged
    assert max_dev(dist.values, ref.values) < 1e-9


@pytest.mark.parametrize("comms", [{"radius": 0.0}, {"failure_rate": 1.0}])
def test_no_link_gives_each_robot_its_single_robot_solution(comms):
    spec = crossing_spec(3)
    g = ub.compile_spec(spec)
    sol, rep = solve_distributed(g, covariances=False, comms=CommsSettings(**comms), tol=1e-12)
    assert rep["total_messages_external"] == 0 and rep["total_messages_external_received"] == 0
    together = solve_gtsam(g, spec=spec, covariances=False)
    assert max_dev(sol.stack("x"), together.stack("x")) > 1e-3, "the team solution must differ, or nothing is tested"
    for i, rob in enumerate(spec.robots):
        alone = dataclasses.replace(spec, robots=(rob,), collisions=False)
        ref = solve_gtsam(ub.compile_spec(alone), spec=alone, covariances=False)
        assert max_dev(sol.stack("x")[i], ref.stack("x")[0]) < 1e-9
        assert max_dev(sol.stack("u")[i], ref.stack("u")[0]) < 1e-9


def test_message_counts_equal_the_hand_count():
    """Two robots, N = 2, tracking mode with collision factors at k = 1, 2 (owned by robot 0).

    After set-up each robot's chain has 2 dynamics factors (u absorbed, tracking folded in): one chain
    pass is 4 messages per chain factor = 8 per robot. Each exchange of a hinge: robot 1 -> robot 0
    (variable to factor), robot 0 -> robot 1 (factor to variable), and 2 internal messages at robot 0.
    One outer step: robot 0: 8 + 2 * 2 = 12 internal, 2 external sent, 2 received; robot 1: 8, 2, 2.
    A message on a 4-dimensional state is 4 + 10 float64 = 112 bytes.
    """
    spec = crossing_spec(2, horizon=2)
    spec = dataclasses.replace(spec, mode="tracking")
    g = ub.compile_spec(spec, collisions=True)
    eng = DistributedGBP(g)
    eng.solve(max_iters=1, tol=0.0, covariances=False)
    rep = eng.report()
    assert int(message_bytes(4)) == 112
    assert rep["messages_internal"].tolist() == [12, 8]
    assert rep["messages_external"].tolist() == [2, 2]
    assert rep["messages_external_received"].tolist() == [2, 2]
    assert rep["bytes_external"].tolist() == [224, 224]
    assert rep["bytes_internal"].tolist() == [12 * 112, 8 * 112]
    assert rep["pair_messages"].tolist() == [[0, 2], [2, 0]]
    eng.solve(max_iters=3, tol=0.0, covariances=False)  # three more outer steps: the counts add up
    assert eng.report()["messages_external"].tolist() == [8, 8]
    assert eng.report()["per_step_messages_external"].shape == (4, 2)


@pytest.mark.parametrize("exchanges", [1, 2])
def test_a_perfect_network_skips_carrying_the_messages_and_changes_nothing(exchanges, monkeypatch):
    """On a lossless network the exchange hands the messages over directly (``Transport.lossless``), and
    only the hinges that can say something send (a second exchange's beliefs take in theirs alone); the
    means, every message and every counter equal those of the same solve with each message of every hinge
    carried through ``send`` and ``deliver``."""
    from unigbp_bench.solvers.transport import Transport

    spec = crossing_spec(3, external_iters=exchanges)
    g = ub.compile_spec(spec)
    runs, direct = {}, []
    lossless = Transport.lossless
    monkeypatch.setattr(Transport, "lossless", lambda self: direct.append(lossless(self)) or direct[-1])
    for carried in (False, True):
        if carried:
            assert direct and all(direct)  # the first solve took the direct hand-over, every exchange
            monkeypatch.setattr(Transport, "lossless", lambda self: False)
        eng = DistributedGBP(g, comms=spec.comms)
        sol = eng.solve(max_iters=40, tol=0.0, covariances=False)
        assert any(eb.silent().any() and not eb.silent().all() for eb in eng.cross)  # some hinges out of contact
        runs[carried] = (sol.values, eng.msg_eta.copy(), eng.msg_lam.copy(), eng.report())
    (v0, e0, l0, r0), (v1, e1, l1, r1) = runs[False], runs[True]
    assert np.array_equal(v0, v1) and np.array_equal(e0, e1) and np.array_equal(l0, l1)
    assert r0["total_messages_external"] > 0
    for key, value in r0.items():
        assert np.array_equal(value, r1[key]), key


@pytest.mark.parametrize("policy", ["reuse", "zero"])
def test_a_dropped_message_is_reused_or_zeroed(policy):
    g = ub.compile_spec(crossing_spec(2))
    eng = DistributedGBP(g, comms=CommsSettings(stale_policy=policy))
    eng.solve(max_iters=3, tol=0.0, covariances=False)  # early: the messages still move
    eb = eng.cross[0]
    ln = eng.links[eb.index]
    far = eb.slots[ln.external]
    before = eng.msg_lam[far].copy(), eng.msg_eta[far].copy()
    received = eng.report()["total_messages_external_received"]
    eng.comms = dataclasses.replace(eng.comms, drop_probability=1.0 - 1e-12)  # every message lost
    eng.solve(max_iters=1, tol=0.0, covariances=False)
    rep = eng.report()
    assert rep["total_messages_external_received"] == received  # sent, never received
    assert rep["per_step_messages_external"][-1].sum() > 0
    # the owner did compute new messages: they differ from what the far robot holds now
    assert max_dev(ln.sent_eta[ln.external], before[1]) > 1e-9
    if policy == "reuse":
        assert np.array_equal(eng.msg_lam[far], before[0]) and np.array_equal(eng.msg_eta[far], before[1])
    else:
        assert not np.any(eng.msg_lam[far]) and not np.any(eng.msg_eta[far])


def test_a_network_that_stops_being_lossless_starts_the_owners_copies_from_now():
    """On a lossless network the owners keep no copies (they are the messages); replacing the comms by a lossy
    network between solves makes them from the messages and beliefs of that moment, as a shift does."""
    g = ub.compile_spec(crossing_spec(3))
    eng = DistributedGBP(g)
    eng.solve(max_iters=3, tol=0.0, covariances=False)
    eb = eng.cross[0]
    ln = eng.links[eb.index]
    assert not ln.copies
    bel_eta, msg_eta = eng.bel_eta[eb.ids].copy(), eng.msg_eta[eb.slots].copy()
    eng.comms = dataclasses.replace(eng.comms, drop_probability=0.5)
    assert ln.copies
    np.testing.assert_array_equal(ln.sent_eta, msg_eta)
    np.testing.assert_array_equal(ln.held_eta, bel_eta - msg_eta)


def test_same_seed_same_counts_other_seed_other_counts():
    g = ub.compile_spec(crossing_spec(3))

    def counts(seed):
        eng = DistributedGBP(g, comms=CommsSettings(drop_probability=0.3, failure_rate=0.34, seed=seed))
        eng.solve(max_iters=20, tol=0.0, covariances=False, raise_on_divergence=False)
        return eng.report(), eng.means.copy()

    a, mu_a = counts(1)
    b, mu_b = counts(1)
    c, _ = counts(2)
    assert np.array_equal(a["per_step_messages_external_received"], b["per_step_messages_external_received"])
    assert np.array_equal(mu_a, mu_b)
    assert a["blackout"].sum() == 1  # round(0.34 * 3)
    assert not np.array_equal(a["per_step_messages_external_received"], c["per_step_messages_external_received"])


def test_messages_stay_within_the_radius():
    spec = crossing_spec(4)
    g = ub.compile_spec(spec)
    starts = np.array([r.start[:2] for r in spec.robots])
    dist = np.linalg.norm(starts[:, None] - starts[None], axis=-1)
    radius = float(np.sort(dist[0])[2]) + 1e-6  # robot 0 reaches two others, not the third
    far = np.zeros(4)
    far[:] = [0, 0, 0, 100.0]
    positions = starts + far[:, None]  # robot 3 far from everyone
    eng = DistributedGBP(g, comms=CommsSettings(radius=radius), positions=positions)
    eng.solve(max_iters=10, tol=0.0, covariances=False)
    rep = eng.report()
    d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
    assert np.all(rep["pair_messages"][d > radius] == 0)
    assert np.any(rep["pair_messages"][d <= radius] > 0)
    assert rep["neighbours"][3] == 0 and rep["messages_external"][3] == 0
    assert rep["messages_external_received"][3] == 0


def test_delay_reaches_the_same_fixed_point_later():
    g = ub.compile_spec(crossing_spec(2))
    ref, _ = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000)
    late, rep = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000, comms=CommsSettings(delay=2))
    assert late.converged and late.iterations > ref.iterations
    assert max_dev(late.values, ref.values) < 1e-9
    # messages sent in the last two exchanges are still in flight: 2 exchanges x 20 hinges x 2 messages
    assert rep["total_messages_external"] - rep["total_messages_external_received"] == 2 * 2 * 20


def test_more_iterations_per_outer_step_count_and_reach_the_same_fixed_point():
    g = ub.compile_spec(crossing_spec(2))
    one, rep1 = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000)
    many, rep2 = solve_distributed(g, covariances=False, tol=1e-12, max_iters=5000,
                                   comms=CommsSettings(internal_iters=2, external_iters=3))
    assert many.converged and max_dev(many.values, one.values) < 1e-9
    assert rep2["exchanges"] == 3 * rep2["steps"]
    # per outer step: 3 exchanges of 20 hinges (one message each way), and two chain passes of 20 factors
    np.testing.assert_array_equal(rep2["per_step_messages_external"], 3 * 20)
    np.testing.assert_array_equal(rep2["per_step_messages_internal"][:, 1], 2 * 4 * 20)
    np.testing.assert_array_equal(rep2["per_step_messages_internal"][:, 0], 2 * 4 * 20 + 3 * 2 * 20)
    assert rep1["per_step_messages_external"][0].tolist() == [20, 20]


@pytest.mark.parametrize("formulation, steps", [("paper", 1), ("gbpplanner", 0)])
def test_a_window_rewired_to_new_neighbours_holds_what_a_new_warm_started_engine_would(formulation, steps):
    """A team window shifted in place with other neighbours (its hinges rewired: some pairs stay, some come,
    some go) holds exactly the messages, means and linearisation point of a new engine compiled for the new
    pairs and warm-started from the old one, its beliefs to rounding, and both solve to the same answer."""
    from unigbp_bench.graph import collision_rewired, retarget
    from unigbp_bench.solvers.distributed import neighbour_pairs
    from unigbp_bench.studies.scenarios import scenario_spec

    spec = scenario_spec("circle-swap", 6, formulation)
    N, dt = spec.horizon, spec.dt
    starts = np.array([r.start for r in spec.robots])  # 3 m apart on a circle, planned through its centre
    comms = CommsSettings(radius=3.2)
    pairs = neighbour_pairs(starts[:, :2], comms.radius, N)
    moved = starts.copy()
    moved[0, :2] = [0.0, 1.0]  # robot 0 nearer robot 2, out of robot 5's range
    new_pairs = neighbour_pairs(moved[:, :2], comms.radius, N)
    old_set, new_set = ({tuple(p) for p in P.tolist()} for P in (pairs, new_pairs))
    assert old_set - new_set and new_set - old_set and old_set & new_set, "pairs must stay, come and go"
    g = ub.compile_spec(spec, horizon=N, starts=starts, collision_pairs=pairs)
    eng = DistributedGBP(g, comms=comms, positions=starts[:, :2])
    eng.solve(max_iters=5, tol=0.0, covariances=False, raise_on_divergence=False)
    eng.advance(0)  # a shift map and a cluster schedule of the old hinges, which the rewiring must forget
    eng.schedule("cluster")
    (eb,) = [b for b in eng.cross if not b.linear]
    assert eng.state.holding(eb).any()
    t0 = steps * dt
    fresh = DistributedGBP(ub.compile_spec(spec, t0=t0, horizon=N, starts=moved, collision_pairs=new_pairs),
                           comms=comms, positions=moved[:, :2], step=1)
    fresh.warm_start(eng, shift=steps)
    retarget(g, spec, t0=t0, starts=moved)
    eng.shift(g, 1, moved[:, :2], steps=steps, collisions=collision_rewired(g, new_pairs))
    assert np.array_equal(g.batches[-1].var_ids, fresh.graph.batches[-1].var_ids)
    for name in ("msg_eta", "msg_lam", "means", "lin_point"):
        assert np.array_equal(getattr(eng, name), getattr(fresh, name)), name
    np.testing.assert_allclose(eng.bel_lam, fresh.bel_lam, rtol=1e-12, atol=1e-12 * np.abs(fresh.bel_lam).max())
    np.testing.assert_array_equal(eng.report()["neighbours"], fresh.report()["neighbours"])
    eng.advance(0)
    fresh.advance(0)
    assert np.array_equal(eng.msg_lam, fresh.msg_lam) and np.array_equal(eng.lin_point, fresh.lin_point)
    a, b = (e.solve(schedule="cluster", max_iters=2, tol=0.0, covariances=False, raise_on_divergence=False)
            for e in (eng, fresh))
    np.testing.assert_allclose(a.values, b.values, rtol=1e-9, atol=1e-9)
    transport, msg_lam = eng.transport, eng.msg_lam.copy()
    with pytest.raises(ValueError, match="no collision factors left"):  # refused before anything moves
        eng.shift(g, 2, moved[:, :2], steps=steps, collisions=np.zeros((0, 2), dtype=np.int64))
    assert eng.transport is transport and np.array_equal(eng.msg_lam, msg_lam)
    assert eng.graph.layout is g.layout and np.array_equal(g.layout.window.collision_pairs, new_pairs)
    a = eng.solve(max_iters=5, tol=0.0, covariances=False, raise_on_divergence=False)
    b = fresh.solve(max_iters=5, tol=0.0, covariances=False, raise_on_divergence=False)
    np.testing.assert_allclose(a.values, b.values, rtol=1e-9, atol=1e-9)
    assert eng.report()["total_bytes_external"] == fresh.report()["total_bytes_external"]
