"""The true system of a closed-loop run: the plant, its noise draws and its measurement schedule.

The plant evolves only by its own equation, x <- A_d x + B_d u + w (w ~ N(0, process covariance) when the
spec asks for process noise); a controller sees it only through z = C x + v, v ~ N(0, measurement
covariance), at the steps k with ``k % time.measurement_period == 0`` (C = the spec's sensor matrix,
default I). Every noise sample of a run is drawn before it starts, from the spec's noise seed and the
run's seed: every controller of a study meets the same noise.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.spec import Spec


def n_steps(spec: Spec) -> int:
    """K, the number of control steps in ``time.duration``."""
    return int(round(spec.duration / spec.dt))


def measured(spec: Spec, k: int) -> bool:
    """Whether step k has a measurement (every ``time.measurement_period`` steps, from k = 0)."""
    return k % spec.measurement_period == 0


def _noise_factor(cov: np.ndarray) -> np.ndarray:
    """L (d, d) with L L^T = cov for a PSD covariance (eigen-decomposition: zero eigenvalues allowed)."""
    lam, V = np.linalg.eigh(cov)
    return V * np.sqrt(np.maximum(lam, 0.0))


def draw_noise(spec: Spec, K: int, seed: int) -> tuple[np.ndarray, np.ndarray]:
    """The noise of one run: process noise w (R, K, n) and measurement noise v (R, K+1, m_y).

    Drawn from ``numpy.random.default_rng([spec.noise.seed, seed])``, w first, then v. The std form
    scales unit normals by the standard deviations; a full covariance multiplies them by a square root
    of it.

    Parameters
    ----------
    spec : Spec
        Its ``noise`` table (process / measurement std or covariance), robots and dimensions.
    K : int
        Control steps of the run.
    seed : int
        The run's seed.
    """
    rng = np.random.default_rng([spec.noise.seed, seed])
    R, n, nz = spec.n_robots, spec.n, spec.noise
    w = rng.normal(size=(R, K, n))
    w = w * nz.process_std if nz.process_cov is None else w @ _noise_factor(nz.process_cov).T
    v = rng.normal(size=(R, K + 1, spec.m_y))
    v = v * nz.measurement_std if nz.measurement_cov is None else v @ _noise_factor(nz.measurement_cov).T
    return w, v


def noise_free(spec: Spec, std: float = 1e-6) -> Spec:
    """A copy with (almost) perfect sensing and no process noise, for the T2-in-closed-loop check.

    Its measurement standard deviation (and the model's ``sigma_measurement``) is ``std`` (units of the
    measured quantities) on every channel; the process noise is zero.
    """
    noise = dataclasses.replace(spec.noise, measurement_std=np.full(spec.m_y, std), process_std=np.zeros(spec.n),
                                measurement_cov=None, process_cov=None)
    return dataclasses.replace(spec, noise=noise, weights=dataclasses.replace(spec.weights, sigma_measurement=std))


class Plant:
    """The true robots: x <- A_d x + B_d u + w_k; measurements z = C x + v_k.

    Parameters
    ----------
    spec : Spec
        Dynamics ``A_d`` (n, n), ``B_d`` (n, m), sensor ``C`` (m_y, n) and the robots' start states.
    w, v : ndarray (R, K, n), (R, K+1, m_y)
        The run's process and measurement noise (:func:`draw_noise`).

    Attributes
    ----------
    x : ndarray (R, n)
        The true state now (replaced, never written in place, at every step).
    k : int
        The current step.
    """

    def __init__(self, spec: Spec, w: np.ndarray, v: np.ndarray):
        self.A, self.B, self.C, self.w, self.v = spec.A_d, spec.B_d, spec.sensor, w, v
        self.x = np.array([r.start for r in spec.robots], dtype=np.float64)
        self.k = 0

    def measure(self) -> np.ndarray:
        """z (R, m_y) at the current step."""
        return self.x @ self.C.T + self.v[:, self.k]

    def step(self, u: np.ndarray) -> None:
        """Apply the inputs u (R, m) over one step."""
        self.x = self.x @ self.A.T + u @ self.B.T + self.w[:, self.k]
        self.k += 1
