"""The simulation loop: what it records, in which order it asks the controller, and its settings."""

import dataclasses

import numpy as np
import pytest

from unigbp_bench.control import LoopSettings, Observation, draw_noise, n_steps, references, simulate
from unigbp_bench.spec import load_spec


class Recorder:
    """A controller that applies a fixed input sequence and reports the measurement as its estimate."""

    name = "recorder"

    def __init__(self, u):
        self.u, self.calls = u, []

    def reset(self, spec, settings):
        self.spec, self.iterations = spec, 0
        self.calls.append(("reset", settings))

    def act(self, obs: Observation):
        self.calls.append(("act", obs.k, obs.has_z))
        self.estimate = obs.z @ np.linalg.pinv(self.spec.sensor).T
        self.planned = np.full((self.spec.n_robots, self.spec.n), float(obs.k))
        self.iterations += 1
        return self.u[:, obs.k]

    def finish(self, obs: Observation):
        self.calls.append(("finish", obs.k, obs.has_z))
        self.estimate = obs.z @ np.linalg.pinv(self.spec.sensor).T

    def record(self):
        return {}


class Bar:
    n = 0

    def update(self, k):
        self.n += k


def test_simulate_runs_the_plant_and_records_what_the_controller_did():
    spec = dataclasses.replace(load_spec("exp1"), duration=1.5, measurement_period=2)
    spec = dataclasses.replace(spec, noise=dataclasses.replace(spec.noise, process_std=np.full(4, 1e-2)))
    K, R = n_steps(spec), spec.n_robots
    u = np.random.default_rng(3).normal(size=(R, K, 2))
    ctrl, bar, s = Recorder(u), Bar(), LoopSettings(window=4)
    run = simulate(spec, ctrl, s, seed=7, progress=bar)
    assert ctrl.calls == [("reset", s)] + [("act", k, k % 2 == 0) for k in range(K)] + [("finish", K, K % 2 == 0)]
    assert run.controller == "recorder" and run.gbp_iterations == K and bar.n == K
    w, v = draw_noise(spec, K, seed=7)
    x = np.array([r.start for r in spec.robots])
    for k in range(K + 1):
        np.testing.assert_allclose(run.x_true[:, k], x, rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.z[:, k], x @ spec.sensor.T + v[:, k], rtol=0, atol=1e-12)
        np.testing.assert_allclose(run.x_est[:, k], run.z[:, k], rtol=0, atol=1e-12)  # full-state sensor
        if k < K:
            x = x @ spec.A_d.T + u[:, k] @ spec.B_d.T + w[:, k]
    np.testing.assert_array_equal(run.u, u)
    np.testing.assert_array_equal(run.plan[:, 0], run.x_true[:, 0])  # the start, then what act planned
    np.testing.assert_array_equal(run.plan[:, 1:, 0], np.broadcast_to(np.arange(K, dtype=float), (R, K)))
    np.testing.assert_array_equal(run.ref, references(spec, K))
    assert run.x_filt is None and run.comms is None and run.seconds_per_step > 0


def test_loop_settings_refuse_an_unknown_policy_or_carry():
    with pytest.raises(ValueError, match="policy"):
        LoopSettings(policy="rolling")
    with pytest.raises(ValueError, match="carry"):
        LoopSettings(carry="future")


def test_gbp_settings_override_only_what_the_loop_sets():
    spec = load_spec("exp3")
    g = LoopSettings(schedule="flood", tol=1e-5).gbp_settings(spec)
    assert (g.schedule, g.tol, g.max_iters) == ("flood", 1e-5, spec.solver.max_iters)
    assert LoopSettings().gbp_settings(spec) == spec.solver
