"""The GBP controller on one graph over the whole run (the paper's code).

Applied inputs are clamped (a prior of precision :data:`CLAMP` at the applied value); the sensor
node of every step exists from the start with a zero (uninformative) prior, switched to the
measurement's prior when it arrives. One control step k: GBP iterates (``LoopSettings.iters``, or to
convergence), the controller applies the belief mean of u_k and clamps it; the next measurement is
put on its sensor node and GBP iterates again to absorb it.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.control.gbp_steps import belief_means, iterate
from unigbp_bench.control.loop import LoopSettings, Observation
from unigbp_bench.control.plant import n_steps
from unigbp_bench.graph import compile_spec
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.spec import Spec

CLAMP = 1e12  # precision that clamps an applied input in the full-horizon graph


class FullHorizonGBP:
    """The full-horizon GBP controller (see the module docstring).

    Attributes
    ----------
    W_sens : ndarray (m_y, m_y)
        The sensor node's prior precision, the inverse measurement covariance.
    X, U, Y : ndarray (R, K+1), (R, K), (R, K+1)
        Variable ids of the states, inputs and sensor nodes (after the first step).
    """

    name = "gbp"

    def reset(self, spec: Spec, settings: LoopSettings) -> None:
        self.spec, self.settings, self.K = spec, settings, n_steps(spec)
        W = np.linalg.solve(spec.noise.measurement_covariance(), np.eye(spec.m_y))
        self.W_sens = 0.5 * (W + W.T)
        self.engine = None
        self.iterations = 0

    def _build(self, z: np.ndarray) -> None:
        """Compile the run's graph, switch every sensor node off but x_0's (at z_0) and iterate."""
        spec, K = self.spec, self.K
        R, m_y = spec.n_robots, spec.m_y
        mask = np.ones((R, K + 1), bool)
        g = compile_spec(spec, horizon=K, measurements={"z": np.zeros((R, K + 1, m_y)), "mask": mask})
        self.engine = GBP(g, self.settings.gbp_settings(spec))
        self.Y = np.array([[g.id(i, "y", k) for k in range(K + 1)] for i in range(R)])
        self.U = np.array([[g.id(i, "u", k) for k in range(K)] for i in range(R)])
        self.X = np.array([[g.id(i, "x", k) for k in range(K + 1)] for i in range(R)])
        self.engine.set_prior(self.Y[:, 1:].ravel(), np.zeros((R * K, m_y, m_y)), np.zeros((R * K, m_y)))
        self._measure(0, z)
        self.iterations += iterate(self.engine, self.settings)

    def _measure(self, k: int, z: np.ndarray) -> None:
        R, m_y = self.spec.n_robots, self.spec.m_y
        self.engine.set_prior(self.Y[:, k], np.broadcast_to(self.W_sens, (R, m_y, m_y)), z @ self.W_sens)

    def _absorb(self, obs: Observation) -> None:
        """The second half of step k-1: step k's measurement (else its sensor node keeps the zero
        prior: uninformative), then the iterations that absorb it."""
        if obs.has_z:
            self._measure(obs.k, obs.z)
        self.iterations += iterate(self.engine, self.settings)

    def act(self, obs: Observation) -> np.ndarray:
        k = obs.k
        if k == 0:
            self._build(obs.z)
        else:
            self._absorb(obs)
        self.iterations += iterate(self.engine, self.settings)
        u = belief_means(self.engine, self.U[:, k])
        self.estimate = belief_means(self.engine, self.X[:, k])
        self.planned = belief_means(self.engine, self.X[:, k + 1])
        m, R = self.spec.m, self.spec.n_robots
        self.engine.set_prior(self.U[:, k], np.broadcast_to(self.spec.weights.R + CLAMP * np.eye(m), (R, m, m)),
                              u @ (CLAMP * np.eye(m)))
        return u

    def finish(self, obs: Observation) -> None:
        self._absorb(obs)
        self.estimate = belief_means(self.engine, self.X[:, obs.k])

    def record(self) -> dict:
        return {}
