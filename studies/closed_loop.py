"""The online loop (MODEL.md section 6): a simulated plant, noisy sensors, and two controllers.

* The **true plant** evolves only by x <- A_d x + B_d u (+ process noise N(0, process_std^2) when the
  spec asks); a controller sees it only through z = x + N(0, measurement_std^2).
* The **GBP controller** keeps one factor graph. One control step: (1) run ``iters`` GBP iterations
  (or to convergence), read u from the belief mean of the current input; (2) apply it to the plant;
  (3) put the new measurement on the sensor node of the new current step; (4) ``iters`` more
  iterations to absorb it. Window policies:

  - ``full``: one graph over the whole run (the paper's code); applied inputs are clamped (a prior
    of precision ``CLAMP`` at the applied value), measurement priors are switched on as they arrive.
  - ``receding``: a window of N steps from the current time, rebuilt each step and warm-started with
    the previous window's messages shifted by one step; the current state enters through the
    previous window's belief of it (mean and covariance, as the start prior) and its measurement.

* The **classical stack**: a filterpy Kalman filter for the state, then an LQR for the input: the
  stationary ``dlqr`` gain with reference feed-forward, or the finite-horizon tracking LQR of T2
  (soft dynamics) over the same window as the GBP controller.

Both controllers get the same noise draws (pre-drawn from the seed).
"""

from __future__ import annotations

import dataclasses
import time
from dataclasses import dataclass

import numpy as np

from unigbp_bench.baselines.kalman import make_filter, spec_noise
from unigbp_bench.baselines.lqr import dlqr_gain, dlqr_tracking_input, finite_horizon_lqr, reference_feedforward
from unigbp_bench.graph import compile_spec, seed_trajectory
from unigbp_bench.settings import CommsSettings, GBPSettings
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.spec import Spec

POLICIES = ("receding", "full")
CONTROLLERS = ("gbp", "lqr", "dlqr")
CLAMP = 1e12  # precision that clamps an applied input in the full-horizon graph


@dataclass(frozen=True)
class LoopSettings:
    """How the closed loop runs.

    Attributes
    ----------
    policy : {"receding", "full"}
    window : int
        Receding-horizon window N (steps).
    iters : int or None
        GBP iterations per half step; None: iterate to ``tol`` (at most ``max_iters``).
    schedule, tol, max_iters : optional
        Override the spec's ``[solver]`` settings (None: the spec's; see :meth:`gbp_settings`).
    comms : CommsSettings or None
        Run the GBP controller distributed (:class:`~unigbp_bench.solvers.distributed.DistributedGBP`)
        over this network; receding policy only. Each control step the neighbours are found from the
        robots' true positions (k-d tree, ``comms.radius``) and the window has collision factors between
        neighbours only: they appear and disappear as robots come in and out of range. Each window is a new
        engine (its blackouts drawn for that step); messages are carried over by the warm start, and a
        message still in flight (``comms.delay``) when the window moves is lost. None: centralised.
    """

    policy: str = "receding"
    window: int = 50
    iters: int | None = None
    schedule: str | None = None
    tol: float | None = None
    max_iters: int | None = None
    comms: CommsSettings | None = None

    def gbp_settings(self, spec: Spec) -> GBPSettings:
        """The GBP controller's settings: the spec's ``[solver]`` table with this loop's overrides."""
        return spec.solver.replace(schedule=self.schedule, tol=self.tol, max_iters=self.max_iters)


@dataclass
class Run:
    """One controller's closed-loop run: true states, inputs, estimates, wall time per step."""

    controller: str
    x_true: np.ndarray  # (R, K+1, n)
    u: np.ndarray  # (R, K, m)
    x_est: np.ndarray  # (R, K+1, n)
    seconds_per_step: float
    gbp_iterations: int = 0
    comms: dict | None = None  # distributed GBP: per control step and robot, see :func:`run_gbp`


def n_steps(spec: Spec) -> int:
    """K, the number of control steps in ``time.duration``."""
    return int(round(spec.duration / spec.dt))


def references(spec: Spec, K: int) -> np.ndarray:
    """The reference each robot should follow over the run, (R, K+1, n) (the seed for goal-only robots)."""
    return np.array([seed_trajectory(spec, i, 0.0, horizon=K) if r.reference is None
                     else r.reference(spec.dt * np.arange(K + 1)) for i, r in enumerate(spec.robots)])


def draw_noise(spec: Spec, K: int, seed: int):
    """Process noise (R, K, n) and measurement noise (R, K+1, n), the same for every controller."""
    rng = np.random.default_rng([spec.noise.seed, seed])
    R, n = spec.n_robots, spec.n
    w = rng.normal(size=(R, K, n)) * spec.noise.process_std
    v = rng.normal(size=(R, K + 1, n)) * spec.noise.measurement_std
    return w, v


class Plant:
    """The true robots: x <- A_d x + B_d u + w; measurements z = x + v."""

    def __init__(self, spec: Spec, w: np.ndarray, v: np.ndarray):
        self.A, self.B, self.w, self.v = spec.A_d, spec.B_d, w, v
        self.x = np.array([r.start for r in spec.robots], dtype=np.float64)
        self.k = 0

    def measure(self) -> np.ndarray:
        return self.x + self.v[:, self.k]

    def step(self, u: np.ndarray) -> None:
        self.x = self.x @ self.A.T + u @ self.B.T + self.w[:, self.k]
        self.k += 1


def _gbp_solve(engine: GBP, s: LoopSettings) -> int:
    if s.iters is None:
        return engine.solve(covariances=False).iterations
    engine.solve(max_iters=s.iters, tol=0.0, covariances=False)
    return s.iters


def _means(engine: GBP, ids) -> np.ndarray:
    d = int(engine.vdim[ids[0]])
    return engine.means[ids, :d]


def _distributed_window(spec: Spec, s: LoopSettings, positions: np.ndarray, k: int, N: int, **compile_args):
    """A receding window for the distributed controller: collision factors between robots within
    ``comms.radius`` of each other now (every step of the window), and its engine."""
    from unigbp_bench.solvers.distributed import DistributedGBP, neighbour_pairs

    pairs = neighbour_pairs(positions, s.comms.radius, N) if spec.collisions and spec.n_robots > 1 else None
    g = compile_spec(spec, horizon=N, collision_pairs=pairs, **compile_args)
    return g, DistributedGBP(g, s.gbp_settings(spec), comms=s.comms, positions=positions, step=k)


def run_gbp(spec: Spec, s: LoopSettings, w, v, progress=None) -> Run:
    """The GBP controller in closed loop (see the module docstring).

    With ``s.comms`` the controller is distributed and the run's ``comms`` holds, per control step k
    and robot (arrays (K + 1, R)): ``messages_external``, ``bytes_external`` (sent),
    ``messages_external_received``, ``messages_internal``, ``neighbours``, ``blackout``."""
    K, R, n, m = n_steps(spec), spec.n_robots, spec.n, spec.m
    plant = Plant(spec, w, v)
    x_true, u_all, x_est = np.zeros((R, K + 1, n)), np.zeros((R, K, m)), np.zeros((R, K + 1, n))
    x_true[:, 0] = plant.x
    W_sens = np.diag(spec.noise.measurement_std ** -2.0)
    iters = 0
    t0 = time.perf_counter()
    z = plant.measure()
    counts = {} if s.comms is not None else None
    if s.comms is not None and s.policy != "receding":
        raise ValueError("the distributed GBP controller runs the receding policy")
    if s.policy == "full":
        mask = np.ones((R, K + 1), bool)
        g = compile_spec(spec, horizon=K, measurements={"z": np.zeros((R, K + 1, n)), "mask": mask})
        engine = GBP(g, s.gbp_settings(spec))
        Y = np.array([[g.id(i, "y", k) for k in range(K + 1)] for i in range(R)])
        U = np.array([[g.id(i, "u", k) for k in range(K)] for i in range(R)])
        X = np.array([[g.id(i, "x", k) for k in range(K + 1)] for i in range(R)])
        engine.set_prior(Y[:, 1:].ravel(), np.zeros((R * K, n, n)), np.zeros((R * K, n)))
        engine.set_prior(Y[:, 0], np.broadcast_to(W_sens, (R, n, n)), z @ W_sens)
        iters += _gbp_solve(engine, s)
        for k in range(K):
            iters += _gbp_solve(engine, s)
            u = _means(engine, U[:, k])
            x_est[:, k] = _means(engine, X[:, k])
            engine.set_prior(U[:, k], np.broadcast_to(spec.weights.R + CLAMP * np.eye(m), (R, m, m)),
                             u @ (CLAMP * np.eye(m)))
            plant.step(u)
            u_all[:, k], x_true[:, k + 1] = u, plant.x
            z = plant.measure()
            engine.set_prior(Y[:, k + 1], np.broadcast_to(W_sens, (R, n, n)), z @ W_sens)
            iters += _gbp_solve(engine, s)
            if progress is not None:
                progress.update(1)
        x_est[:, K] = _means(engine, X[:, K])
    else:
        N = s.window
        starts = np.array([r.start for r in spec.robots], dtype=np.float64)
        covs = np.broadcast_to(spec.weights.sigma_start ** 2 * np.eye(n), (R, n, n))
        prev = None
        for k in range(K + 1):
            zk = np.zeros((R, N + 1, n))
            zk[:, 0] = z
            mask = np.zeros((R, N + 1), bool)
            mask[:, 0] = True
            window = dict(t0=k * spec.dt, starts=starts, start_cov=covs, measurements={"z": zk, "mask": mask})
            if counts is None:
                g = compile_spec(spec, horizon=N, **window)
                engine = GBP(g, s.gbp_settings(spec))
            else:
                g, engine = _distributed_window(spec, s, plant.x[:, :2], k, N, **window)
            if prev is not None:
                engine.warm_start(prev, shift=1)
            iters += _gbp_solve(engine, s)
            if counts is not None:
                rep = engine.report()
                for key in ("messages_external", "bytes_external", "messages_external_received",
                            "messages_internal", "neighbours", "blackout"):
                    counts.setdefault(key, []).append(rep[key])
            X0 = [g.id(i, "x", 0) for i in range(R)]
            x_est[:, k] = _means(engine, X0)
            if k == K:
                break
            u = _means(engine, [g.id(i, "u", 0) for i in range(R)])
            X1 = [g.id(i, "x", 1) for i in range(R)]
            starts, covs = _means(engine, X1).copy(), engine.covariance(X1)
            plant.step(u)
            u_all[:, k], x_true[:, k + 1] = u, plant.x
            z = plant.measure()
            prev = engine
            if progress is not None:
                progress.update(1)
    secs = (time.perf_counter() - t0) / K
    if counts is not None:
        counts = {key: np.array(v) for key, v in counts.items()}
    return Run("gbp", x_true, u_all, x_est, secs, iters, comms=counts)


def run_classical(spec: Spec, law: str, s: LoopSettings, w, v, progress=None) -> Run:
    """Kalman filter (filterpy) -> LQR: ``law`` is "dlqr" (stationary gain + feed-forward) or "lqr"
    (finite-horizon tracking LQR over the GBP controller's window, soft dynamics)."""
    K, R, n, m = n_steps(spec), spec.n_robots, spec.n, spec.m
    Q_proc, R_meas, P0 = spec_noise(spec)
    plant = Plant(spec, w, v)
    x_true, u_all, x_est = np.zeros((R, K + 1, n)), np.zeros((R, K, m)), np.zeros((R, K + 1, n))
    x_true[:, 0] = plant.x
    N = s.window if s.policy == "receding" else K
    long_refs = references(spec, K + N + 1)
    kfs = [make_filter(spec.A_d, spec.B_d, r.start, P0, Q_proc, R_meas) for r in spec.robots]
    K_inf = dlqr_gain(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R)
    u_ff = np.array([reference_feedforward(spec.A_d, spec.B_d, long_refs[i]) for i in range(R)])
    W_dyn = spec.weights.sigma_dynamics ** -2 * np.eye(n)
    t0 = time.perf_counter()
    for k in range(K + 1):
        z = plant.measure()
        for i, kf in enumerate(kfs):
            kf.update(z[i])
            x_est[i, k] = kf.x
        if k == K:
            break
        u = np.zeros((R, m))
        for i in range(R):
            if law == "dlqr":
                u[i] = dlqr_tracking_input(K_inf, x_est[i, k], long_refs[i, k], u_ff[i, k])
            else:
                horizon = N if s.policy == "receding" else K - k
                refs = long_refs[i, k:k + horizon + 1]
                lqr = finite_horizon_lqr(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R, spec.weights.S,
                                         refs, W_dyn=W_dyn)
                u[i] = lqr.policy(0, x_est[i, k])[:m]
        for i, kf in enumerate(kfs):
            kf.predict(u=u[i])
        plant.step(u)
        u_all[:, k], x_true[:, k + 1] = u, plant.x
        if progress is not None:
            progress.update(1)
    return Run(law, x_true, u_all, x_est, (time.perf_counter() - t0) / K)


def run_controller(spec: Spec, controller: str, s: LoopSettings, seed: int, progress=None) -> Run:
    """One controller, one seed."""
    w, v = draw_noise(spec, n_steps(spec), seed)
    if controller == "gbp":
        return run_gbp(spec, s, w, v, progress)
    return run_classical(spec, controller, s, w, v, progress)


def noise_free(spec: Spec, std: float = 1e-6) -> Spec:
    """A copy with (almost) perfect sensing and no process noise, for the T2-in-closed-loop check."""
    noise = dataclasses.replace(spec.noise, measurement_std=np.full(spec.n, std), process_std=np.zeros(spec.n))
    return dataclasses.replace(spec, noise=noise, weights=dataclasses.replace(spec.weights, sigma_measurement=std))
