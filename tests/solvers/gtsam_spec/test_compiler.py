"""The independent compilation (:mod:`unigbp_bench.solvers.gtsam_spec.compiler`, spec -> GTSAM's own
factors) against GBP on the IR, and the mutation tests: a small change to one in-house template (or its
compile step) must make the two disagree, because the GTSAM side does not run that code."""

import dataclasses

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import factors as fac
from unigbp_bench import graph as ir
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers import gtsam_spec
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.studies import verify

TOL = verify.TOL  # T0's tolerance


# --------------------------------------------------------------------------------------------
# GBP (IR) == independent GTSAM
# --------------------------------------------------------------------------------------------


def _check(spec, covariances=True, **window):
    d = verify.backend_deviation(spec, covariances=covariances, **window)
    assert d["gtsam"].solver == "gtsam" and d["gtsam"].converged and d["gbp"].converged
    assert d["means"] < TOL
    if covariances:
        assert d["covariances"] < TOL
    return d


@pytest.mark.parametrize("name", ["exp1", "exp2", "exp3"])
def test_shipped_specs_agree_without_collisions(name):
    _check(dataclasses.replace(ub.load_spec(name), horizon=30, collisions=False))


def test_swap_with_active_hinges_agrees_frozen_at_the_independent_map():
    d = _check(verify.SWAP, covariances=False)
    xs = d["gtsam"].stack("x")[:, :, :2]
    assert np.min(np.linalg.norm(xs[0] - xs[1], axis=1)) < verify.SWAP.weights.safety_radius  # hinges active


@pytest.mark.slow
@pytest.mark.parametrize("name", ["exp2", "exp3"])
def test_shipped_collision_specs_agree_frozen_at_the_independent_map(name):
    _check(ub.load_spec(name), covariances=False)


def _window(spec, rng, period, known):
    R, N = spec.n_robots, spec.horizon
    z = rng.normal(size=(R, N + 1, spec.m_y))
    mask = np.zeros((R, N + 1), bool)
    mask[:, ::period] = True
    w = {"measurements": {"z": z, "mask": mask}}
    if known:
        w.update(known_inputs=rng.normal(scale=0.3, size=(R, N, spec.m)), objective=False)
    else:
        w["start_cov"] = np.broadcast_to(0.02 * np.eye(spec.n), (R, spec.n, spec.n)).copy()
    return w


@pytest.mark.parametrize("seed", range(6))
def test_random_specs_agree(seed):
    rng = np.random.default_rng(100 + seed)
    mode = ("tracking", "planning")[seed % 2]
    spec = random_spec(rng, robots=1 + seed % 3, mode=mode, horizon=int(rng.integers(6, 14)),
                       full_weights=bool(seed % 2))
    if seed % 3 == 2:
        spec = verify.position_sensor(spec)
    _check(spec)
    _check(spec, **_window(spec, rng, period=1 + seed % 3, known=False))
    _check(spec, **_window(spec, rng, period=2, known=True))


def test_hard_dynamics_and_collision_pairs_and_t0():
    spec = random_spec(np.random.default_rng(9), robots=1, mode="tracking", horizon=10)
    g = ub.compile_spec(spec)
    a, b = ub.solve(g, spec=spec, solver="gtsam", hard_dynamics=True), solve_gtsam_ir(g, hard_dynamics=True)
    assert a.solver == "gtsam-hard" and b.solver == "gtsam-ir-hard"
    np.testing.assert_allclose(a.values, b.values, atol=1e-9)
    x, u = a.stack("x")[0], a.stack("u")[0]
    np.testing.assert_allclose(x[1:], x[:-1] @ spec.A_d.T + u @ spec.B_d.T, atol=1e-10)
    sw = verify.SWAP
    pairs = np.array([[0, 1, k] for k in range(5, 15)])
    d = verify.backend_deviation(sw, collision_pairs=pairs)
    assert d["means"] < TOL and len(gtsam_spec.compile_window(sw, collision_pairs=pairs).hinge_keys) == 10

# --------------------------------------------------------------------------------------------
# mutation tests: one template (or compile step) changed, in this process only
# --------------------------------------------------------------------------------------------


def _unary_scaled(name, kind, s=1.01):
    return lambda dim, *a: fac.LinearTemplate(name, (kind,), (s * np.eye(dim),))


def _measure_case():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=12)
    return spec, _window(spec, np.random.default_rng(1), period=2, known=False)


def _known_case():
    spec = dataclasses.replace(ub.load_spec("exp1"), horizon=12)
    return spec, _window(spec, np.random.default_rng(2), period=1, known=True)


def _tracking_case():
    return dataclasses.replace(ub.load_spec("exp1"), horizon=12), {}


def _planning_case():
    return dataclasses.replace(ub.load_spec("exp2"), horizon=12, collisions=False), {}


def _swap_case():
    return verify.SWAP, {}


def _gbpplanner_case():
    return dataclasses.replace(verify.GBP_SWAP, collisions=False), {}


def _gbpplanner_hinge_case():
    """The gbpplanner swap (robot radius 0.5 m: d_s = 2.2 r = 1.1 m, not r* = 1.32 m)."""
    return verify.GBP_SWAP, {}


class _SlowClock(fac.ConstantVelocity):
    """Constant-velocity dynamics whose transition uses 1.01 dt: inconsistent on purpose."""

    def transition(self, dt):
        return super().transition(1.01 * np.asarray(dt))


def _horizon_shifted(spec, starts, horizon):
    return _ORIGINAL_HORIZON(spec, starts, horizon) + np.array([0.01, 0.0, 0.0, 0.0])


def _seed_shifted(spec, robot, t0=0.0, start=None, horizon=None):
    return _ORIGINAL_SEED(spec, robot, t0, start, horizon) + np.array([0.01, 0.0, 0.0, 0.0])


class _HalfJacobian(fac.Collision):
    """The hinge with its Jacobians halved (residual unchanged): inconsistent on purpose."""

    def jacobians(self, xs, params=None):
        return [0.5 * J for J in super().jacobians(xs, params)]


_ORIGINAL_SEED = ir.seed_trajectory
_ORIGINAL_HORIZON = ir.seeds.horizon_targets
_ORIGINAL_CV = fac.cv_precision
_ORIG = {name: getattr(fac, name) for name in ("dynamics", "dynamics_known_input", "measurement", "Collision")}

#: mutant -> (what is patched, the replacement, the case that uses it)
MUTANTS = {
    "start J = 1.01 I": (fac, "start", _unary_scaled("start", "x"), _tracking_case),
    "dynamics B_d x 1.02": (fac, "dynamics", lambda A, B: _ORIG["dynamics"](A, 1.02 * B), _tracking_case),
    "dynamics_known_input A_d x (1 + 1e-3)": (fac, "dynamics_known_input",
                                              lambda A: _ORIG["dynamics_known_input"](A * 1.001), _known_case),
    "effort J = 1.01 I": (fac, "effort", _unary_scaled("effort", "u"), _tracking_case),
    "tracking J = 1.01 I": (fac, "tracking", _unary_scaled("tracking", "x"), _tracking_case),
    "plan_tracking J_r = -1.01 I": (fac, "plan_tracking", lambda n: fac.LinearTemplate(
        "plan_tracking", ("x", "r"), (np.eye(n), -1.01 * np.eye(n))), _planning_case),
    "reference_prior J = 1.01 I": (fac, "reference_prior", _unary_scaled("reference_prior", "r"), _planning_case),
    "sensor_prior J = 1.01 I": (fac, "sensor_prior", _unary_scaled("sensor_prior", "y"), _measure_case),
    "measurement C x 1.01": (fac, "measurement", lambda n, C=None: _ORIG["measurement"](
        n, 1.01 * (np.eye(n) if C is None else C)), _measure_case),
    "collision radius 1.1 r*": (fac, "Collision", lambda n, radius: _ORIG["Collision"](n, 1.1 * radius), _swap_case),
    "collision Jacobian x 0.5": (fac, "Collision", _HalfJacobian, _swap_case),
    "compile step: seed + 1 cm in x": (ir.seeds, "seed_trajectory", _seed_shifted, _planning_case),
    "constant_velocity precision 4/dt -> 4.4/dt": (fac, "cv_precision", lambda dt, s, q=2: _ORIGINAL_CV(dt, s, q) * (
        1 + 0.1 * np.kron([[0, 0], [0, 1]], np.eye(2))), _gbpplanner_case),
    "constant_velocity F with 1.01 dt": (fac, "ConstantVelocity", _SlowClock, _gbpplanner_case),
    "horizon_prior J = 1.01 I": (fac, "horizon_prior", _unary_scaled("horizon_prior", "x"), _gbpplanner_case),
    "compile step: horizon target + 1 cm in x": (ir.seeds, "horizon_targets", _horizon_shifted, _gbpplanner_case),
    "hinge distance r* instead of 2.2 r": (ub.spec.Spec, "hinge_distance", lambda self: self.weights.safety_radius,
                                           _gbpplanner_hinge_case),
}


def mutation_deviation(mutant: str, monkeypatch) -> float:
    """max |GBP - independent GTSAM| on the mutant's case, with the mutant in place."""
    module, attr, new, case = MUTANTS[mutant]
    spec, window = case()
    monkeypatch.setattr(module, attr, new)
    try:
        return verify.backend_deviation(spec, **window)["means"]
    finally:
        monkeypatch.undo()


@pytest.mark.parametrize("mutant", list(MUTANTS))
def test_every_template_mutant_is_detected(mutant, monkeypatch):
    spec, window = MUTANTS[mutant][3]()
    assert verify.backend_deviation(spec, **window)["means"] < TOL  # unmutated: they agree
    assert mutation_deviation(mutant, monkeypatch) > 100 * TOL


@pytest.mark.parametrize("mutant", [m for m in MUTANTS if not m.startswith("collision")])
def test_verify_t0_flags_every_mutant(mutant, monkeypatch):
    module, attr, new, _case = MUTANTS[mutant]
    cases = verify.Cases(0, horizon=12)
    monkeypatch.setattr(module, attr, new)
    claims = {c.id: c for c in verify.t0_claims(cases)}
    assert not claims["T0-means"].ok and claims["T0-means"].max_abs_deviation > 100 * TOL


@pytest.mark.parametrize("mutant", [m for m in MUTANTS if m.startswith("collision")])
def test_verify_t0_flags_the_collision_mutants(mutant, monkeypatch):
    module, attr, new, _case = MUTANTS[mutant]
    cases = verify.Cases(0, horizon=12)
    assert {c.id: c for c in verify.t0_claims(cases)}["T0-means"].ok
    monkeypatch.setattr(module, attr, new)
    claims = {c.id: c for c in verify.t0_claims(cases)}
    worst = claims["T0-means"].detail["max_abs_deviation_per_case"]
    assert not claims["T0-means"].ok and worst["swap-frozen-hinge/sweep-vs-independent-map"] > 100 * TOL
