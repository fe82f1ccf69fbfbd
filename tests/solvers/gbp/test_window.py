"""Receding windows: a window advanced in place against a new engine warm-started from it."""

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench.solvers import GBP, solve_gtsam


def _receding_windows(name="exp3", N=12):
    """Two windows of a spec, one step apart, from different start states: same variables and factors."""
    spec = ub.load_spec(name)
    starts = np.array([r.start for r in spec.robots], dtype=float)
    later = starts + np.array([0.05, -0.02, 0.1, 0.0])
    cov = np.broadcast_to(1e-4 * np.eye(4), (2, 4, 4))
    return (ub.compile_spec(spec, horizon=N, starts=starts),
            ub.compile_spec(spec, t0=spec.dt, horizon=N, starts=later, start_cov=cov))

def _copy_numbers(dst, src):
    for a, b in zip(dst.batches, src.batches, strict=True):
        assert a.name == b.name and np.array_equal(a.var_ids, b.var_ids)
        a.W, a.params = b.W, b.params
    dst.set_init(src.init)

@pytest.mark.parametrize("schedule", ["sweep", "cluster"])
def test_advance_in_place_equals_a_new_warm_started_engine(schedule):
    """A window moved forward in place (its numbers rewritten, GBP.advance) holds the state a new engine
    warm-started from it would, and solves to the same answer, GTSAM's."""
    g1, g2 = _receding_windows()
    moved = GBP(g1, schedule=schedule)
    moved.solve(covariances=False)
    fresh = GBP(g2, schedule=schedule)
    fresh.warm_start(moved, shift=1)
    _copy_numbers(g1, g2)
    moved.advance(1)
    np.testing.assert_array_equal(moved.msg_eta, fresh.msg_eta)
    np.testing.assert_array_equal(moved.msg_lam, fresh.msg_lam)
    np.testing.assert_array_equal(moved.lin_point, fresh.lin_point)
    np.testing.assert_allclose(moved.prior_lam, fresh.prior_lam, rtol=1e-13, atol=1e-13)
    np.testing.assert_allclose(moved.prior_eta, fresh.prior_eta, rtol=1e-13, atol=1e-13)
    a, b = moved.solve(covariances=False), fresh.solve(covariances=False)
    assert a.converged and b.converged and a.iterations == b.iterations
    np.testing.assert_allclose(a.values, b.values, atol=1e-12)
    ref = solve_gtsam(g2, spec=ub.load_spec("exp3"), covariances=False)
    np.testing.assert_allclose(a.values, ref.values, atol=1e-6)


def _reference_map(prev, new, shift):
    """transfer_map by dictionaries: each factor keyed by its template and its variables' (robot, kind,
    step - shift), each variable by (robot, kind, step - shift)."""
    def keys(red, sh):
        g = red.graph
        var = [(int(r), k, int(s) - sh) for r, k, s in zip(red.vrobot, g.kind, red.vstep, strict=True)]
        out = {}
        for eb in red.batches:
            for ids, slots in zip(eb.ids, eb.slots, strict=True):
                out[(g.batches[eb.index].name, tuple(var[v] for v in ids))] = slots
        return out, {v: i for i, v in enumerate(var)}
    (fo, vo), (fn, vn) = keys(prev, shift), keys(new, 0)
    pairs = sorted((int(d), int(s)) for key, slots in fn.items() if key in fo
                   for d, s in zip(slots, fo[key], strict=True))
    moved = sorted((i, vo[v]) for v, i in vn.items() if v in vo)
    return pairs, moved


@pytest.mark.parametrize("formulation", ["paper", "gbpplanner"])
@pytest.mark.parametrize("shift", [0, 1])
def test_transfer_map_pairs_every_factor_and_variable_with_its_shifted_self(formulation, shift):
    """Two team windows whose neighbours differ (hinges appear and go): the vectorised map is the
    dictionary one, factor by factor and variable by variable."""
    from unigbp_bench.solvers.distributed import neighbour_pairs
    from unigbp_bench.solvers.gbp.window import transfer_map
    from unigbp_bench.studies.scenarios import scenario_spec
    spec = scenario_spec("circle-swap", 6, formulation)
    pos = np.array([r.start[:2] for r in spec.robots])
    a = GBP(ub.compile_spec(spec, collision_pairs=neighbour_pairs(pos, 5.0, spec.horizon))).reduced
    b = GBP(ub.compile_spec(spec, collision_pairs=neighbour_pairs(0.7 * pos, 5.0, spec.horizon))).reduced
    dst, src, new, old = transfer_map(a, b, shift)
    pairs, moved = _reference_map(a, b, shift)
    assert sorted(zip(dst.tolist(), src.tolist(), strict=True)) == pairs
    assert list(zip(new.tolist(), old.tolist(), strict=True)) == moved
    hinges = [eb for eb in b.batches if not eb.linear]
    assert hinges and len(pairs) < b.n_slots, "some factors must be new, or nothing is tested"


@pytest.mark.parametrize("k", [1, 2, 3])
def test_match_finds_each_row_or_none(k):
    """The row matching behind transfer_map, one integer key per row or (huge entries) unique rows,
    against a search row by row."""
    from unigbp_bench.solvers.gbp.window import match_rows
    rng = np.random.default_rng(k)
    for scale in (30, 2 ** 40):
        for _ in range(20):
            old = np.unique(rng.integers(0, scale, (int(rng.integers(0, 40)), k)) % 31 * (scale // 30), axis=0)
            new = np.unique(rng.integers(0, scale, (int(rng.integers(1, 40)), k)) % 31 * (scale // 30), axis=0)
            rng.shuffle(old)
            want = [next((i for i, r in enumerate(old) if np.array_equal(r, q)), -1) for q in new]
            assert match_rows(old, new).tolist() == want


def test_a_warm_start_carries_the_messages_the_full_map_would():
    """A team window warm-started from one whose hinges partly hold messages (the map built for those alone)
    holds exactly the messages, means and linearisation point of a copy along the map of every factor."""
    import dataclasses

    from unigbp_bench.solvers.distributed import DistributedGBP, neighbour_pairs
    from unigbp_bench.solvers.gbp.window import transfer_map
    from unigbp_bench.studies.scenarios import scenario_spec
    spec = scenario_spec("circle-swap", 6, "gbpplanner")
    pos = np.array([r.start[:2] for r in spec.robots])
    spec = dataclasses.replace(spec, robots=[dataclasses.replace(r, start=np.r_[0.25 * r.start[:2], r.start[2:]])
                                             for r in spec.robots])  # robots close together: hinges in contact
    prev = DistributedGBP(ub.compile_spec(spec, collision_pairs=neighbour_pairs(0.25 * pos, 20.0, spec.horizon)))
    prev.solve(max_iters=4, tol=0.0, covariances=False, raise_on_divergence=False)
    (eb,) = [b for b in prev.cross if not b.linear]
    held = prev.state.holding(eb)
    assert held.any() and not held.all(), "some hinges must hold messages and some not"
    new = DistributedGBP(ub.compile_spec(spec, collision_pairs=neighbour_pairs(0.2 * pos, 20.0, spec.horizon)))
    new.warm_start(prev, shift=1)
    dst, src, v_new, v_old = transfer_map(prev.reduced, new.reduced, 1)
    msg_eta, msg_lam = np.zeros_like(new.msg_eta), np.zeros_like(new.msg_lam)
    msg_eta[dst], msg_lam[dst] = prev.msg_eta[src], prev.msg_lam[src]
    np.testing.assert_array_equal(new.msg_eta, msg_eta)
    np.testing.assert_array_equal(new.msg_lam, msg_lam)
    np.testing.assert_array_equal(new.means[v_new], prev.means[v_old])
    np.testing.assert_array_equal(new.lin_point[v_new], prev.lin_point[v_old])
