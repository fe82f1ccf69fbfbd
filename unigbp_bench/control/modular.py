"""The modular stack (planning specs): planner (GTSAM) -> Kalman filter (filterpy) -> tracking LQR.

The stack the unified graph replaces. Each step k: the filter absorbs z_k (when step k has a
measurement); the planner solves the planning window of the spec from t_k = k dt (the spec's reference
priors, goals and collision factors, no sensor nodes) with its start prior at the filter's estimate
(sigma_start), with GTSAM: the spec's window compiled once, then retargeted in place and warm-started
from the previous plan shifted by one step; the finite-horizon tracking LQR (soft dynamics, weights
Q, R, S) over the planned states gives u_k from the estimate. ``Run.gbp_iterations`` counts the
planner's Gauss-Newton iterations.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench import api
from unigbp_bench.control.estimators import KalmanBank
from unigbp_bench.control.kf_lqr import TrackingGains
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.control.plant import n_steps
from unigbp_bench.graph import compile_spec, retarget, shift_values
from unigbp_bench.spec import Spec

MODULAR = "modular"


class ModularStack:
    """The planner -> KF -> LQR stack (see the module docstring).

    Raises
    ------
    ValueError
        From :meth:`reset`, for a tracking-mode spec (no planning part to plan with).
    """

    name = MODULAR

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        if spec.mode != "planning":
            raise ValueError(f"{spec.name}: the modular baseline needs a planning-mode spec, got {spec.mode!r}")
        self.spec, self.K = spec, n_steps(spec)
        self.window = settings.window if settings.policy == "receding" else None
        self.filters = KalmanBank(spec)
        self.gains = TrackingGains(spec)
        self.planner = self.solution = None  # the planning window's graph and its last solution
        self.iterations = 0

    def act(self, obs: Observation) -> np.ndarray:
        k = obs.k
        self.estimate = self.filters.update(obs.z, obs.has_z)
        N = self.K - k if self.window is None else self.window
        window = dict(t0=k * self.spec.dt, starts=self.estimate)
        if self.planner is None or self.planner.layout.horizon != N:
            self.planner, initial = compile_spec(self.spec, horizon=N, **window), None
        else:  # the same window one step later: its numbers rewritten in place, the previous plan shifted
            retarget(self.planner, self.spec, **window)
            initial = shift_values(self.planner, self.solution.values)
        self.solution = api.solve(self.planner, solver="gtsam", spec=self.spec, covariances=False, initial=initial)
        self.iterations += self.solution.iterations
        xp = self.solution.stack("x")  # (R, N+1, n)
        u = self.gains(N).first_input(self.estimate, xp)
        self.filters.predict(u)
        self.planned = xp[:, 1]
        return u

    def finish(self, obs: Observation) -> None:
        self.estimate = self.filters.update(obs.z, obs.has_z)

    def record(self) -> dict:
        return {}
