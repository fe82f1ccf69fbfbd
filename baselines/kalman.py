"""Kalman filter (filterpy) and an RTS smoother that keeps the input term B u.

Model (docs/model.md#t1), k = 0..N:

    x_{k+1} = A x_k + B u_k + w_k,   w_k ~ N(0, Q_proc),   Q_proc = sigma_dynamics^2 I
    z_k     = H x_k + v_k,           v_k ~ N(0, R_meas),   R_meas = measurement covariance
                                                                    + sigma_measurement^2 I
    x_0     ~ N(m_0, P_0)            (the start prior)

H (m_y, n) is the spec's sensor matrix C (default I); the measurement covariance is ``noise.measurement_cov``
or diag(measurement_std^2). A step without a measurement (``time.measurement_period`` > 1, or a mask)
skips the update: filterpy's ``update(None)`` keeps the prediction.

Filter (filterpy ``KalmanFilter.batch_filter`` with ``update_first=True``: update with z_k, then
predict k+1):

    K_k = P_k|k-1 H^T (H P_k|k-1 H^T + R_meas)^-1
    x_k|k = x_k|k-1 + K_k (z_k - H x_k|k-1),    P_k|k = (I - K_k H) P_k|k-1 (Joseph form in filterpy)
    x_k+1|k = A x_k|k + B u_k,                  P_k+1|k = A P_k|k A^T + Q_proc

RTS smoother, backwards from x_N|N, using the filter's *predicted* means (which contain B u_k):

    C_k = P_k|k A^T P_k+1|k^-1
    x_k|N = x_k|k + C_k (x_k+1|N - x_k+1|k)
    P_k|N = P_k|k + C_k (P_k+1|N - P_k+1|k) C_k^T

filterpy's own ``rts_smoother`` recomputes the prediction as A x_k|k, dropping B u_k (filterpy
issue #164): :func:`naive_filterpy_rts` calls it as-is, to show the difference.
"""

from __future__ import annotations

from dataclasses import dataclass

import numpy as np
from filterpy.kalman import KalmanFilter


@dataclass
class KalmanRun:
    """Filtered (``mu``, ``cov``) and one-step-predicted (``mu_pred[k]`` = x_k+1|k) moments."""

    mu: np.ndarray  # (N+1, n)
    cov: np.ndarray  # (N+1, n, n)
    mu_pred: np.ndarray  # (N+1, n); the last one predicts past the window
    cov_pred: np.ndarray
    kf: KalmanFilter


def make_filter(A, B, m0, P0, Q_proc, R_meas, H=None) -> KalmanFilter:
    """A filterpy KalmanFilter; ``H`` (m_y, n) is the measurement matrix (default I)."""
    n, m = np.asarray(B).shape
    H = np.eye(n) if H is None else np.array(H, float)
    kf = KalmanFilter(dim_x=n, dim_z=H.shape[0], dim_u=m)
    kf.F, kf.B, kf.H = np.array(A, float), np.array(B, float), H
    kf.Q, kf.R = np.array(Q_proc, float), np.array(R_meas, float)
    kf.x, kf.P = np.array(m0, float).copy(), np.array(P0, float).copy()
    return kf


def kalman_filter(A, B, u, z, m0, P0, Q_proc, R_meas, H=None, mask=None) -> KalmanRun:
    """Run filterpy's batch filter over measurements z (N+1, m_y) with known inputs u (N, m).

    ``H`` (m_y, n) is the measurement matrix (default I); ``mask`` (N+1,) bool marks the steps that
    have a measurement (default all): the others skip the update. The input after the last
    measurement is taken as zero (its prediction is not used).
    """
    kf = make_filter(A, B, m0, P0, Q_proc, R_meas, H)
    u = np.asarray(u, dtype=np.float64)
    us = list(u) + [np.zeros(u.shape[1])]
    z = np.asarray(z, dtype=np.float64)
    mask = np.ones(len(z), bool) if mask is None else np.asarray(mask, bool)
    zs = [zk if on else None for zk, on in zip(z, mask, strict=True)]
    mu, cov, mu_p, cov_p = kf.batch_filter(zs, us=us, update_first=True)
    return KalmanRun(mu=np.asarray(mu), cov=np.asarray(cov), mu_pred=np.asarray(mu_p),
                     cov_pred=np.asarray(cov_p), kf=kf)


def rts_smoother(A, run: KalmanRun):
    """Smoothed means (N+1, n) and covariances (N+1, n, n), the input term kept (see module doc)."""
    mu, cov, mu_p, cov_p = run.mu, run.cov, run.mu_pred, run.cov_pred
    xs, Ps = mu.copy(), cov.copy()
    A = np.asarray(A, dtype=np.float64)
    for k in range(len(mu) - 2, -1, -1):
        # C_k = P_k|k A^T P_k+1|k^-1, by a solve with the symmetric P_k+1|k
        C = np.linalg.solve(cov_p[k], A @ cov[k]).T
        xs[k] = mu[k] + C @ (xs[k + 1] - mu_p[k])
        Pk = cov[k] + C @ (Ps[k + 1] - cov_p[k]) @ C.T
        Ps[k] = 0.5 * (Pk + Pk.T)
    return xs, Ps


def naive_filterpy_rts(run: KalmanRun):
    """filterpy's ``rts_smoother`` called as its documentation shows: wrong when B u != 0."""
    xs, Ps, _, _ = run.kf.rts_smoother(run.mu, run.cov)
    return np.asarray(xs), np.asarray(Ps)


def spec_noise(spec):
    """(Q_proc, R_meas, P_0) of a spec: sigma_dynamics^2 I (n, n), the measurement covariance +
    sigma_measurement^2 I (m_y, m_y), sigma_start^2 I (n, n) (docs/model.md#t1). The sensor matrix is
    ``spec.sensor``."""
    n, w = spec.n, spec.weights
    Q_proc = w.sigma_dynamics ** 2 * np.eye(n)
    R_meas = spec.noise.measurement_covariance() + w.sigma_measurement ** 2 * np.eye(spec.m_y)
    return Q_proc, R_meas, w.sigma_start ** 2 * np.eye(n)
