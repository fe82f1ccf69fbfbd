"""State estimators of the closed loop: the GBP controller's message from the past, and the Kalman
filter (filterpy) of the classical and modular stacks.

Both estimate with the model of :func:`~unigbp_bench.baselines.kalman.spec_noise`: process covariance
sigma_dynamics^2 I, measurement covariance the spec's plus sigma_measurement^2 I, start prior
N(start, sigma_start^2 I). A step without a measurement (``time.measurement_period``) skips the update.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.baselines.kalman import kalman_filter, make_filter, spec_noise
from unigbp_bench.control.plant import measured
from unigbp_bench.graph import compile_spec, sensor_precision, start_precision
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.spec import Spec


class PastMessage:
    """The receding window's state from the past: x_k's belief from its start prior and its measurement,
    and the message it sends x_{k+1} through the dynamics factor with u_k fixed at the applied input.

    The factors before x_k (start prior N(prior_mean, prior_cov); the sensor node y_k with its prior at
    z_k and the measurement factor, when ``has_z``) and the dynamics factor with the input clamped
    (``dynamics_known_input``) form a two-step estimation graph per robot, with none of the window's
    control costs; the engine solves it exactly (one chain pass) and x_{k+1}'s belief there is the
    dynamics factor's message to it. In Kalman filter terms the pair is (x_k|k, P_k|k) and
    (x_k+1|k, P_k+1|k) with process covariance sigma_dynamics^2 I.

    The graph is compiled once, with the input clamped at zero; a call gives x_k and y_k their new
    priors (:meth:`GBP.set_prior`) and solves. The clamped input enters the dynamics factor's residual
    x_{k+1} - A_d x_k - B_d u_k only as a translation, so the message for input u_k is the one for zero
    moved by B_d u_k, with the same covariance.

    Calling it with ``prior_mean`` (R, n), ``prior_cov`` (R, n, n), ``z`` (R, m_y) (read when ``has_z``)
    and the applied input ``u`` (R, m) returns ``x_filt, P_filt, x_pred, P_pred``: (R, n), (R, n, n),
    (R, n), (R, n, n).
    """

    def __init__(self, spec: Spec):
        R, n, m_y = spec.n_robots, spec.n, spec.m_y
        self.spec = spec
        mask = np.zeros((R, 2), bool)
        mask[:, 0] = True  # a sensor node at x_k; its prior is set at every call
        self.graph = compile_spec(spec, horizon=1, objective=False, collisions=False,
                                  starts=np.zeros((R, n)), measurements={"z": np.zeros((R, 2, m_y)), "mask": mask},
                                  known_inputs=np.zeros((R, 1, spec.m)))
        self.engine = GBP(self.graph, schedule="sweep")
        self.X = self.graph.ids("x", [0, 1]).T.reshape(-1)  # x_k of every robot, then x_{k+1}
        self.Y = self.graph.ids("y", [0])[:, 0]
        self.W_sens = sensor_precision(spec)

    def __call__(self, prior_mean, prior_cov, z, has_z: bool, u) -> tuple:
        spec = self.spec
        R, n, m_y = spec.n_robots, spec.n, spec.m_y
        W0 = start_precision(spec, prior_cov)
        W_y = np.broadcast_to(self.W_sens if has_z else np.zeros((m_y, m_y)), (R, m_y, m_y))
        z = np.zeros((R, m_y)) if not has_z else np.asarray(z, dtype=np.float64)
        self.engine.set_prior(self.X[:R], W0, np.einsum("rij,rj->ri", W0, prior_mean), self.Y, W_y, z @ W_y[0])
        self.engine.solve(covariances=False)  # a tree: exact in one pass, the chain's beliefs its marginals
        mean = self.engine.means[self.X, :n]
        cov = self.engine.covariance(self.X)  # only the two states'; the sensor leaf's are not needed
        return mean[:R], cov[:R], mean[R:] + np.asarray(u, dtype=np.float64) @ spec.B_d.T, cov[R:]


class KalmanBank:
    """One filterpy Kalman filter per robot, each started at its robot's start state.

    Parameters
    ----------
    spec : Spec
        Dynamics, sensor matrix, robots and the noise model (:func:`spec_noise`).
    """

    def __init__(self, spec: Spec):
        Q_proc, R_meas, P0 = spec_noise(spec)
        self.filters = [make_filter(spec.A_d, spec.B_d, r.start, P0, Q_proc, R_meas, spec.sensor)
                        for r in spec.robots]

    def update(self, z: np.ndarray, has_z: bool) -> np.ndarray:
        """Absorb z_k (R, m_y) when ``has_z`` (else keep the prediction); returns x_k|k (R, n)."""
        for i, kf in enumerate(self.filters):
            kf.update(z[i] if has_z else None)  # None: no measurement, keep the prediction
        return np.array([kf.x for kf in self.filters])

    def predict(self, u: np.ndarray) -> None:
        """Predict step k+1 with the applied inputs u_k (R, m)."""
        for i, kf in enumerate(self.filters):
            kf.predict(u=u[i])


def kalman_replay(spec: Spec, u: np.ndarray, z: np.ndarray) -> np.ndarray:
    """The Kalman filter (filterpy) fed a run's applied inputs and measurements: x_k|k, (R, K+1, n).

    ``u`` (R, K, m) and ``z`` (R, K+1, m_y) as a :class:`~unigbp_bench.control.loop.Run` holds them; the
    steps without a measurement (``time.measurement_period``) skip the update. The model is
    :func:`spec_noise`'s, the start the spec's. What the receding GBP controller's ``x_filt`` must equal
    (verify's T1-closed-loop).
    """
    Q_proc, R_meas, P0 = spec_noise(spec)
    mask = np.array([measured(spec, k) for k in range(z.shape[1])])
    return np.array([kalman_filter(spec.A_d, spec.B_d, u[i], z[i], r.start, P0, Q_proc, R_meas, H=spec.sensor,
                                   mask=mask).mu for i, r in enumerate(spec.robots)])
