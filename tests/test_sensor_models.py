"""Sensor and noise models: y = C x + v, full covariances, missing measurements, any n >= 1.

Every backend against independent references: GTSAM's exact sparse solve, filterpy's Kalman filter
(H, R, skipped updates) with the input-aware RTS pass, and filterpy's own ``rts_smoother`` where the
inputs are zero (it is exact then).
"""

import dataclasses

import numpy as np
import pytest

from unigbp_bench import api
from unigbp_bench.baselines.kalman import kalman_filter, naive_filterpy_rts, rts_smoother, spec_noise
from unigbp_bench.control import LoopSettings, draw_noise, n_steps, noise_free, run_controller
from unigbp_bench.graph import compile_spec
from unigbp_bench.spec import SpecError, parse_spec

FULL_COV = [[4e-4, 1e-4], [1e-4, 2e-4]]


def doc(**over):
    d = {"name": "sensors", "mode": "tracking", "time": {"dt": 0.1, "horizon": 15},
         "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0], "sigma_measurement": 0.02},
         "robots": [{"start": [1.0, -1.0, 0.5, 0.2],
                     "reference": {"type": "circle", "center": [0.0, 0.0], "radius": 1.5, "omega": 0.3}}]}
    for key, value in over.items():
        table, _, name = key.partition(".")
        if name:
            d.setdefault(table, {})[name] = value
        else:
            d[table] = value
    return d


def estimate_all(spec, mask, seed=0, inputs=True):
    """The T1 graph with inputs clamped, solved by GBP and GTSAM; and KF + RTS for robot 0."""
    rng = np.random.default_rng(seed)
    N = spec.horizon
    u = rng.normal(scale=2.0, size=(1, N, spec.m)) if inputs else np.zeros((1, N, spec.m))
    z = rng.normal(scale=0.3, size=(1, N + 1, spec.m_y))
    g = compile_spec(spec, objective=False, known_inputs=u, measurements={"z": z, "mask": mask[None]})
    gbp = api.solve(g, solver="gbp", tol=1e-13, max_iters=5000)
    gtsam = api.solve(g, solver="gtsam", spec=spec)
    Q_proc, R_meas, P0 = spec_noise(spec)
    run = kalman_filter(spec.A_d, spec.B_d, u[0], z[0], spec.robots[0].start, P0, Q_proc, R_meas,
                        H=spec.sensor, mask=mask)
    return gbp, gtsam, run


def assert_equal_estimates(gbp, gtsam, xs, Ps):
    assert gbp.converged
    for sol in (gbp, gtsam):
        np.testing.assert_allclose(sol.stack("x")[0], xs, atol=1e-8, rtol=0)
        np.testing.assert_allclose(sol.stack_cov("x")[0], Ps, atol=1e-10, rtol=1e-7)


def test_position_preset_and_matrix():
    s = parse_spec(doc(model={"sensor": "position"}))
    np.testing.assert_array_equal(s.sensor, [[1, 0, 0, 0], [0, 1, 0, 0]])
    assert s.m_y == 2 and s.noise.measurement_std.shape == (2,)
    s = parse_spec(doc(model={"C": [[1.0, 0.0, 0.5, 0.0]]}))
    assert s.sensor.shape == (1, 4) and s.m_y == 1
    s = parse_spec(doc())
    np.testing.assert_array_equal(s.sensor, np.eye(4))
    s = parse_spec(doc(model={"sensor": "position"}, noise={"measurement_cov": FULL_COV, "process_cov": np.diag(
        [0.0, 0.0, 1e-4, 1e-4]).tolist()}, time={"dt": 0.1, "horizon": 5, "measurement_period": 3}))
    np.testing.assert_array_equal(s.noise.measurement_covariance(), FULL_COV)
    np.testing.assert_allclose(s.noise.measurement_std, np.sqrt([4e-4, 2e-4]))
    assert s.measurement_period == 3 and s.noise.process_covariance()[0, 0] == 0.0


@pytest.mark.parametrize("over,key,text", [
    ({"model": {"sensor": "position", "C": [[1.0, 0, 0, 0]]}}, "model.sensor", "not both"),
    ({"model": {"sensor": "range"}}, "model.sensor", "expected one of 'position'"),
    ({"model": {"C": [[1.0, 0.0]]}}, "model.C[0]", "expected 4 values"),
    ({"noise": {"measurement_std": 0.1, "measurement_cov": np.eye(4).tolist()}}, "noise.measurement_cov", "not both"),
    ({"noise": {"process_std": 0.1, "process_cov": np.eye(4).tolist()}}, "noise.process_cov", "not both"),
    ({"model": {"sensor": "position"}, "noise": {"measurement_cov": np.eye(4).tolist()}}, "noise.measurement_cov",
     "expected 2 rows"),
    ({"noise": {"measurement_cov": [[1.0, 2.0], [2.0, 1.0]]}, "model": {"sensor": "position"}},
     "noise.measurement_cov", "positive definite"),
    ({"noise": {"measurement_cov": [[1.0, 0.1], [0.0, 1.0]]}, "model": {"sensor": "position"}},
     "noise.measurement_cov", "not symmetric"),
    ({"noise": {"process_cov": (-np.eye(4)).tolist()}}, "noise.process_cov", "semidefinite"),
    ({"noise": {"measurement_cov": [0.1, 0.1, 0.1, 0.1]}}, "noise.measurement_cov", "nested list"),
    ({"time": {"dt": 0.1, "horizon": 5, "measurement_period": 0}}, "time.measurement_period", ">= 1"),
    ({"model": {"type": "linear", "A": [[0.0]], "B": [[1.0]], "sensor": "position"}}, "model.sensor", "n >= 2"),
])
def test_bad_sensor_and_noise_keys_are_refused(over, key, text):
    with pytest.raises(SpecError) as e:
        parse_spec(doc(**over), source="s.toml")
    assert e.value.key == key and text in str(e.value) and "\n" not in str(e.value)


@pytest.mark.parametrize("inputs", [False, True])
def test_position_only_full_cov_missing_measurements_gbp_gtsam_kf_rts(inputs):
    spec = parse_spec(doc(model={"sensor": "position"}, noise={"measurement_cov": FULL_COV}))
    mask = np.ones(spec.horizon + 1, bool)
    mask[[2, 3, 7, 8, 9]] = False  # dropped measurements
    gbp, gtsam, run = estimate_all(spec, mask, inputs=inputs)
    xs, Ps = rts_smoother(spec.A_d, run)
    assert_equal_estimates(gbp, gtsam, xs, Ps)
    if not inputs:  # filterpy's own smoother is exact without inputs: a second, fully external reference
        fx, fP = naive_filterpy_rts(run)
        np.testing.assert_allclose(fx, xs, atol=1e-10)
        np.testing.assert_allclose(fP, Ps, atol=1e-12)
    # velocities are not measured: position-only sensing leaves them less certain than positions
    assert np.all(Ps[:, 2, 2] > Ps[:, 0, 0])


def test_measurement_period_matches_a_masked_filter():
    spec = parse_spec(doc(model={"C": [[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.3], [0.5, 0.0, 1.0, 0.0]]},
                          time={"dt": 0.1, "horizon": 14, "measurement_period": 4}))
    mask = np.arange(spec.horizon + 1) % spec.measurement_period == 0
    gbp, gtsam, run = estimate_all(spec, mask, seed=3)
    assert_equal_estimates(gbp, gtsam, *rts_smoother(spec.A_d, run))
    assert gbp.graph.kind.count("y") == mask.sum() == 4


def test_scalar_system():
    d = doc(model={"type": "linear", "A": [[-0.5]], "B": [[2.0]]}, weights={"Q": [3.0], "R": [1.0]},
            noise={"measurement_cov": [[0.04]]})
    d["robots"] = [{"start": [0.7], "reference": {"type": "state", "value": [1.0]}}]
    spec = parse_spec(d)
    assert spec.n == spec.m == spec.m_y == 1
    mask = np.ones(spec.horizon + 1, bool)
    mask[5] = False
    gbp, gtsam, run = estimate_all(spec, mask, seed=1)
    assert_equal_estimates(gbp, gtsam, *rts_smoother(spec.A_d, run))
    # and control: GBP's tracking inputs equal GTSAM's on the scalar system
    a, b = api.solve(spec, solver="gbp", tol=1e-12), api.solve(spec, solver="gtsam")
    np.testing.assert_allclose(a.stack("u"), b.stack("u"), atol=1e-7)


def test_full_covariance_noise_draws_have_that_covariance():
    proc = [[1e-2, 4e-3, 0, 0], [4e-3, 1e-2, 0, 0], [0, 0, 0.0, 0], [0, 0, 0, 1e-3]]  # PSD, singular
    spec = parse_spec(doc(model={"sensor": "position"}, noise={"measurement_cov": FULL_COV, "process_cov": proc}))
    w, v = draw_noise(spec, 40000, seed=0)
    assert w.shape == (1, 40000, 4) and v.shape == (1, 40001, 2)
    np.testing.assert_allclose(np.cov(v[0].T), FULL_COV, atol=6e-6)
    np.testing.assert_allclose(np.cov(w[0].T), proc, atol=3e-4)
    assert np.all(w[0, :, 2] == 0.0)


@pytest.mark.parametrize("period", [1, 3])
def test_closed_loop_position_only_sensing(period):
    spec = parse_spec(doc(model={"sensor": "position"}, time={"dt": 0.1, "horizon": 12, "measurement_period": period,
                                                                "duration": 2.0}))
    spec = noise_free(spec, 1e-6)
    assert spec.m_y == 2 and n_steps(spec) == 20
    s = LoopSettings(window=12, iters=None, tol=1e-11)
    gbp, lqr = (run_controller(spec, c, s, seed=0) for c in ("gbp", "lqr"))
    for run in (gbp, lqr):
        x = run.x_true
        np.testing.assert_allclose(x[:, 1:], x[:, :-1] @ spec.A_d.T + run.u @ spec.B_d.T, atol=1e-12)
    # the KF infers the unmeasured velocities from (almost) exact position fixes, and so does the GBP
    # controller's estimate from the past (the carried start prior and z_k)
    assert np.abs(lqr.x_est - lqr.x_true).max() < 1e-5
    assert np.abs(gbp.x_filt - gbp.x_true).max() < 1e-5
    # the window belief it acts on also holds the window's tracking costs (T4): its velocity is pulled,
    # by less than sigma_dynamics / dt (0.1 m/s) allows
    vel_gap = np.abs(gbp.x_est[..., 2:] - gbp.x_true[..., 2:]).max()
    assert 1e-4 < vel_gap < 0.05
    if period == 1:  # the positions themselves are measured every step
        assert np.abs(gbp.x_est[..., :2] - gbp.x_true[..., :2]).max() < 1e-5


def test_closed_loop_skips_the_kf_update_between_measurements():
    base = parse_spec(doc(model={"sensor": "position"}, noise={"measurement_std": 0.05},
                          time={"dt": 0.1, "horizon": 10, "duration": 1.0}))
    every = run_controller(base, "dlqr", LoopSettings(window=10), seed=0)
    third = run_controller(dataclasses.replace(base, measurement_period=3), "dlqr", LoopSettings(window=10), seed=0)
    # step 1 has no measurement with period 3: its estimate is the prediction of step 0's
    np.testing.assert_array_equal(every.x_est[:, 0], third.x_est[:, 0])
    np.testing.assert_allclose(third.x_est[:, 1], third.x_est[:, 0] @ base.A_d.T + third.u[:, 0] @ base.B_d.T,
                               atol=1e-12)
    assert np.abs(every.x_est[:, 1] - third.x_est[:, 1]).max() > 1e-6
