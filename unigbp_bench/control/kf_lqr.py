"""The classical stacks: a Kalman filter (filterpy) for the state, then an LQR for the input.

``lqr``: the finite-horizon tracking LQR of T2 (soft dynamics, weights Q, R, S) over the GBP
controller's window (``LoopSettings.window``; the full policy: to the run's end); ``dlqr``: the
stationary ``dlqr`` gain with reference feed-forward. Both follow the run's reference (with the
look-ahead the window needs past the run's end) and plan nothing: their ``Run.plan`` is the reference.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.baselines.lqr import LQRGains, dlqr_gain, dlqr_tracking_input, lqr_gains, reference_feedforward
from unigbp_bench.control.estimators import KalmanBank
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.control.plant import n_steps
from unigbp_bench.control.references import references
from unigbp_bench.spec import Spec


class TrackingGains:
    """The soft-dynamics tracking LQR's gains of a spec, one Riccati recursion per horizon N (they do
    not depend on the reference: :func:`~unigbp_bench.baselines.lqr.lqr_gains`); call with N (steps)."""

    def __init__(self, spec: Spec):
        self.spec, self.cache = spec, {}

    def __call__(self, horizon: int) -> LQRGains:
        if horizon not in self.cache:
            sp, w = self.spec, self.spec.weights
            self.cache[horizon] = lqr_gains(sp.A_d, sp.B_d, w.Q, w.R, w.S, horizon,
                                            W_dyn=w.sigma_dynamics ** -2 * np.eye(sp.n))
        return self.cache[horizon]


class _KalmanStack:
    """What both stacks share: the filter bank, the reference over K + N + 1 steps, the recording."""

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        self.K = n_steps(spec)
        self.receding = settings.policy == "receding"
        self.window = settings.window if self.receding else self.K
        self.refs = references(spec, self.K + self.window + 1)  # (R, K+N+2, n)
        self.filters = KalmanBank(spec)
        self.iterations = 0

    def input(self, k: int) -> np.ndarray:
        """u_k (R, m) from the estimate of x_k."""
        raise NotImplementedError

    def act(self, obs: Observation) -> np.ndarray:
        self.estimate = self.filters.update(obs.z, obs.has_z)
        u = self.input(obs.k)
        self.filters.predict(u)
        self.planned = self.refs[:, obs.k + 1]
        return u

    def finish(self, obs: Observation) -> None:
        self.estimate = self.filters.update(obs.z, obs.has_z)

    def record(self) -> dict:
        run_refs = self.refs[:, :self.K + 1]
        return {"ref": run_refs, "plan": run_refs}


class KalmanLQR(_KalmanStack):
    """Kalman filter -> finite-horizon tracking LQR (see the module docstring)."""

    name = "lqr"

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        super().reset(spec, settings)
        self.gains = TrackingGains(spec)

    def input(self, k: int) -> np.ndarray:
        horizon = self.window if self.receding else self.K - k
        return self.gains(horizon).first_input(self.estimate, self.refs[:, k:k + horizon + 1])


class KalmanDLQR(_KalmanStack):
    """Kalman filter -> stationary dlqr gain with reference feed-forward (see the module docstring)."""

    name = "dlqr"

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        super().reset(spec, settings)
        self.gain = dlqr_gain(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R)
        self.u_ff = np.array([reference_feedforward(spec.A_d, spec.B_d, r) for r in self.refs])

    def input(self, k: int) -> np.ndarray:
        return np.array([dlqr_tracking_input(self.gain, self.estimate[i], self.refs[i, k], self.u_ff[i, k])
                         for i in range(len(self.refs))])
