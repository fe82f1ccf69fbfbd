"""``unigbp-bench verify``: Theorem 1 of the paper, claim by claim (docs/model.md#5-theorem-1-claim-by-claim, T0-T5).

Each claim is a :class:`Claim` with a kind:

* ``must-hold``: ok when the largest deviation is <= the tolerance (checked with GBP and GTSAM);
* ``must-fail``: ok when the claim is shown false (deviation > tolerance);
* ``report``: a measured series, ok when it ran.

``run_verify`` writes ``verify.json`` and ``verify.md`` (a walkthrough with figures) and returns the
claims; the CLI exits 0 when every claim is ok.
"""

from __future__ import annotations

import dataclasses
import json
from dataclasses import dataclass, field
from pathlib import Path

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench import tables
from unigbp_bench.baselines.kalman import kalman_filter, naive_filterpy_rts, rts_smoother, spec_noise
from unigbp_bench.baselines.lqr import dlqr_gain, finite_horizon_lqr, spec_lqr
from unigbp_bench.graph import Graph, Layout, compile_spec
from unigbp_bench.io import atomic_savefig, atomic_write_text
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.spec import Spec, load_spec, parse_spec

TOL = 1e-8


@dataclass
class Claim:
    """One checked claim; see the module docstring for ``kind``."""

    id: str
    statement: str
    kind: str
    max_abs_deviation: float
    tolerance: float | None
    cases: int
    detail: dict = field(default_factory=dict)
    ok: bool = False
    value: float | None = None  # a report row's headline figure (``unit`` says what it is)
    unit: str = ""
    deviation_label: str = ""  # a report row: what its max_abs_deviation is, when it is a deviation worth showing

    def __post_init__(self):
        if self.kind == "must-hold":
            self.ok = bool(self.max_abs_deviation <= self.tolerance)
        elif self.kind == "must-fail":
            self.ok = bool(self.max_abs_deviation > self.tolerance)
        else:
            self.ok = bool(np.isfinite(self.max_abs_deviation if self.value is None else self.value))

    def as_dict(self) -> dict:
        return {"id": self.id, "statement": self.statement, "kind": self.kind, "ok": self.ok,
                "max_abs_deviation": _num(self.max_abs_deviation), "tolerance": self.tolerance,
                "value": None if self.value is None else _num(self.value), "unit": self.unit,
                "deviation_label": self.deviation_label, "cases": self.cases, "detail": _jsonable(self.detail)}


def _num(v):
    v = float(v)
    return v if np.isfinite(v) else str(v)


def _jsonable(obj):
    if isinstance(obj, dict):
        return {str(k): _jsonable(v) for k, v in obj.items()}
    if isinstance(obj, list | tuple):
        return [_jsonable(v) for v in obj]
    if isinstance(obj, np.ndarray):
        return _jsonable(obj.tolist())
    if isinstance(obj, np.floating | float):
        return _num(obj)
    if isinstance(obj, np.integer):
        return int(obj)
    if isinstance(obj, np.bool_):
        return bool(obj)
    return obj


def _dev(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def _with(spec: Spec, **weights) -> Spec:
    """A copy of a spec with some weights (or ``measurement_std``, ``collisions``) replaced."""
    noise = spec.noise
    if "measurement_std" in weights:
        ms = np.broadcast_to(np.asarray(weights.pop("measurement_std"), float), (spec.m_y,)).copy()
        noise = dataclasses.replace(noise, measurement_std=ms)
    top = {k: weights.pop(k) for k in ("collisions", "horizon") if k in weights}
    return dataclasses.replace(spec, weights=dataclasses.replace(spec.weights, **weights), noise=noise, **top)


SWAP = parse_spec({"name": "swap", "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 20},
                   "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0]},
                   "robots": [{"start": [-1.5, 0.05, 0.0, 0.0], "goal": [1.5, 0.05]},
                              {"start": [1.5, -0.05, 0.0, 0.0], "goal": [-1.5, -0.05]}]}, "swap")


#: gbpplanner's formulation (docs/model.md section 3): the same head-on swap over a 10 s window of 40 steps of
#: 0.25 s on 15 state variables, constant-velocity dynamics, the horizon prior, the hinge at 2.2 r (robots
#: of 0.5 m: d_s = 1.1 m, apart from r* = 1.32 m)
GBP_SWAP = parse_spec({"name": "gbpplanner-swap", "mode": "planning", "collisions": True,
                       "time": {"dt": 0.25, "horizon": 40}, "model": {"formulation": "gbpplanner"},
                       "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0], "robot_radius": 0.5},
                       "robots": [{"start": [-1.5, 0.05, 0.0, 0.0], "goal": [1.5, 0.05]},
                                  {"start": [1.5, -0.05, 0.0, 0.0], "goal": [-1.5, -0.05]}]}, "gbpplanner-swap")


class Cases:
    """The specs every claim runs on: the shipped ones and ``seeds`` random ones per mode."""

    def __init__(self, seeds: int, horizon: int | None = None):
        """``horizon``: shorten the shipped specs' windows to this (small, fast checks)."""
        self.shipped = {name: load_spec(name) for name in ("exp1", "exp2", "exp3")}
        if horizon is not None:
            self.shipped = {k: _with(v, horizon=horizon) for k, v in self.shipped.items()}
        # graphs with active collision hinges at their MAP (T0's frozen-hinge graphs): the shipped
        # planning specs and a head-on swap of two robots that meet within any window of 20 steps
        self.colliding = {"exp2": self.shipped["exp2"], "exp3": self.shipped["exp3"], "swap": SWAP,
                          "gbpplanner-swap": GBP_SWAP}
        rng = np.random.default_rng(20240601)
        self.random = {}
        for s in range(seeds):
            for mode in ("tracking", "planning"):
                robots = 1 + s % 3
                self.random[f"random-{mode}-{s}"] = random_spec(
                    rng, robots=robots, mode=mode, horizon=int(rng.integers(8, 30)), full_weights=bool(s % 2))

    def tracking(self) -> dict[str, Spec]:
        out = {"exp1": self.shipped["exp1"]}
        out.update({k: v for k, v in self.random.items() if v.mode == "tracking"})
        return out

    def linear(self) -> dict[str, Spec]:
        """Every spec, collision factors off: trees."""
        out = {k: _with(v, collisions=False) for k, v in self.shipped.items()}
        out.update({k: _with(v, collisions=False) for k, v in self.random.items()})
        out["gbpplanner-swap"] = _with(GBP_SWAP, collisions=False)
        return out


# --------------------------------------------------------------------------------------------
# T0: backend agreement
# --------------------------------------------------------------------------------------------


def backend_deviation(spec: Spec, covariances: bool = False, **window) -> dict:
    """GBP on ``compile_spec(spec, **window)`` against the independent GTSAM compilation of the same
    window: ``{"means": max |GBP - GTSAM|, "covariances": ... (when asked; trees only), "gbp": Solution,
    "gtsam": Solution}``. With collision hinges, GBP solves the graph with the hinges frozen at GTSAM's
    solution x* (a linear graph whose MAP is x* exactly when the IR's hinge agrees with docs/model.md)."""
    g = compile_spec(spec, **window)
    ref = solve_gtsam(g, spec=spec, covariances=covariances, tol=1e-13, max_iters=500)
    frozen = any(not b.template.linear for b in g.batches)
    sol = solve_gbp(g.linearised(ref.values) if frozen else g, schedule="sweep", tol=1e-11, max_iters=5000,
                    covariances=covariances)
    out = {"means": _dev(sol.values, ref.values), "gbp": sol, "gtsam": ref}
    if covariances:
        out["covariances"] = max(_dev(a, b) for a, b in zip(sol.cov, ref.cov, strict=True))
    return out


def estimation_windows(spec: Spec, rng) -> dict:
    """Windows with sensor nodes, for T0: ``estimation`` (inputs known and clamped, no objective, a
    measurement every 2nd step) and ``joint`` (the objective and a measurement every 3rd step, a start
    covariance of 0.01 I); measurements simulated from the spec's start under small random inputs."""
    R, N = spec.n_robots, spec.horizon
    u = 0.3 * rng.standard_normal((R, N, spec.m))
    z = np.array([simulate_measurements(spec, i, u[i], rng)[1] for i in range(R)])
    mask2, mask3 = np.zeros(z.shape[:2], bool), np.zeros(z.shape[:2], bool)
    mask2[:, ::2], mask3[:, ::3] = True, True
    return {"estimation": {"known_inputs": u, "objective": False, "measurements": {"z": z, "mask": mask2}},
            "joint": {"measurements": {"z": z, "mask": mask3},
                      "start_cov": np.broadcast_to(0.01 * np.eye(spec.n), (R, spec.n, spec.n)).copy()}}


def t0_claims(cases: Cases) -> list[Claim]:
    """GBP (on the IR of ``compile_spec``) against GTSAM (the independent compilation of the spec,
    :mod:`unigbp_bench.solvers.gtsam_spec`); the frozen-hinge graphs, which only exist as IR, also
    against GTSAM on that IR (``gtsam-ir``)."""
    mean_dev, cov_dev, detail = {}, {}, {}
    for name, spec in cases.linear().items():
        g = compile_spec(spec)
        ref = solve_gtsam(g, spec=spec)
        for schedule in ("sweep", "flood") if name == "exp1" else ("sweep",):
            sol = solve_gbp(g, schedule=schedule, tol=1e-11, max_iters=5000)
            key = f"{name}/{schedule}"
            mean_dev[key] = _dev(sol.values, ref.values)
            cov_dev[key] = max(_dev(a, b) for a, b in zip(sol.cov, ref.cov, strict=True))
            detail[key] = {"iterations": sol.iterations, "converged": sol.converged}
    # sensor nodes, clamped inputs, start covariances: full-state and position-only sensors
    rng = np.random.default_rng(11)
    for name, spec0 in cases.tracking().items():
        for sensor, spec in (("full", spec0), ("position", position_sensor(spec0))):
            for label, window in estimation_windows(spec, rng).items():
                key = f"{name}/{sensor}-sensor-{label}/sweep"
                d = backend_deviation(spec, covariances=True, **window)
                mean_dev[key], cov_dev[key] = d["means"], d["covariances"]
                detail[key] = {"iterations": d["gbp"].iterations, "converged": d["gbp"].converged}
    # loopy linear graphs: the collision hinge frozen at the (independent) GTSAM solution x*. The
    # frozen graph's MAP is x* itself exactly when the IR's hinge has x* as a stationary point too
    loopy, loopy_dev, loopy_cov_dev = {}, {}, {}
    for name, spec in cases.colliding.items():
        g_nl = compile_spec(spec)
        sol_nl = solve_gtsam(g_nl, spec=spec, covariances=False, tol=1e-13, max_iters=500)
        g = g_nl.linearised(sol_nl.values)
        ref = solve_gtsam_ir(g)
        sol = solve_gbp(g, schedule="sweep", tol=1e-11, max_iters=5000)
        loopy_dev[name] = _dev(sol.values, ref.values)
        mean_dev[f"{name}-frozen-hinge/sweep"] = loopy_dev[name]
        mean_dev[f"{name}-frozen-hinge/sweep-vs-independent-map"] = _dev(sol.values, sol_nl.values)
        xs = [v for v in range(g.n_variables) if g.kind[v] == "x"]
        ratios = np.array([np.diag(sol.cov[v])[:2] / np.diag(ref.cov[v])[:2] for v in xs])
        loopy_cov_dev[name] = max(_dev(sol.cov[v], ref.cov[v]) for v in xs)
        col = next(b for b in g_nl.batches if b.name == "collision")
        h = col.template.residual([g_nl.gather(sol_nl.values, col.var_ids[:, j]) for j in range(2)], {})
        active = int(np.sum(h > 0))
        loopy[name] = {"min_variance_ratio_gbp_over_true": float(ratios.min()),
                       "median_variance_ratio": float(np.median(ratios)), "active_hinges": active,
                       "gbp_iterations": sol.iterations, "gbp_converged": sol.converged,
                       "mean_deviation": loopy_dev[name]}
    worst_ratio = min(v["min_variance_ratio_gbp_over_true"] for v in loopy.values())
    return [
        Claim("T0-means", "Converged GBP means equal GTSAM's MAP on every linear graph (trees and the "
              "loopy frozen-hinge graphs)", "must-hold", max(mean_dev.values()), TOL, len(mean_dev),
              {"max_abs_deviation_per_case": mean_dev, "gbp_runs": detail}),
        Claim("T0-covariances-tree", "On trees GBP marginal covariances equal gtsam.Marginals",
              "must-hold", max(cov_dev.values()), TOL, len(cov_dev), {"max_abs_deviation_per_case": cov_dev}),
        Claim("T0-covariances-loopy", "On loopy graphs (two robots, active collision hinges linearised at "
              "the solution) GBP position variances are overconfident: report GBP / true",
              "report", max(loopy_cov_dev.values()), None, len(loopy),
              {"per_spec": loopy, "max_abs_deviation_per_spec": loopy_cov_dev,
               "note": "max_abs_deviation = max |cov_gbp - cov_true| over the states; value = min(var_gbp / var_true)"},
              value=worst_ratio, unit="min position variance ratio GBP / exact",
              deviation_label="max |Σ_GBP - Σ_exact|"),
    ]


# --------------------------------------------------------------------------------------------
# T1: estimation = Kalman filter + RTS smoother
# --------------------------------------------------------------------------------------------


def position_sensor(spec: Spec) -> Spec:
    """A copy that measures positions only (``model.sensor = "position"``: C = [I_2 0]), keeping the
    first two measurement standard deviations."""
    noise = dataclasses.replace(spec.noise, measurement_std=spec.noise.measurement_std[:2].copy(),
                                measurement_cov=None)
    return dataclasses.replace(spec, C=np.eye(2, spec.n), noise=noise)


def simulate_measurements(spec: Spec, robot: int, u: np.ndarray, rng) -> tuple[np.ndarray, np.ndarray]:
    """True states (N+1, n) from the spec's start under inputs u with process noise sigma_dynamics,
    and measurements z = C x + N(0, R_meas), (N+1, m_y)."""
    Q_proc, R_meas, _ = spec_noise(spec)
    N = u.shape[0]
    x = np.zeros((N + 1, spec.n))
    x[0] = spec.robots[robot].start
    for k in range(N):
        x[k + 1] = spec.A_d @ x[k] + spec.B_d @ u[k] + rng.multivariate_normal(np.zeros(spec.n), Q_proc)
    z = x @ spec.sensor.T + rng.multivariate_normal(np.zeros(spec.m_y), R_meas, size=N + 1)
    return x, z


def t1_claims(cases: Cases) -> list[Claim]:
    rng = np.random.default_rng(7)
    devs = {"gbp": {}, "gtsam": {}}
    naive_dev = {}
    specs = dict(cases.tracking())
    specs.update({f"{name}/position-sensor": position_sensor(spec) for name, spec in cases.tracking().items()})
    for name, spec in specs.items():
        R = spec.n_robots
        u = solve_gtsam(compile_spec(spec), spec=spec, covariances=False).stack("u")  # plausible inputs
        z = np.array([simulate_measurements(spec, i, u[i], rng)[1] for i in range(R)])
        g = compile_spec(spec, objective=False, known_inputs=u,
                         measurements={"z": z, "mask": np.ones(z.shape[:2], bool)})
        Q_proc, R_meas, P0 = spec_noise(spec)
        sols = {"gbp": solve_gbp(g, tol=1e-12), "gtsam": solve_gtsam(g, spec=spec)}
        for i in range(R):
            run = kalman_filter(spec.A_d, spec.B_d, u[i], z[i], spec.robots[i].start, P0, Q_proc, R_meas,
                                H=spec.sensor)
            xs, Ps = rts_smoother(spec.A_d, run)
            for solver, sol in sols.items():
                x_map, cov_map = sol.stack("x")[i], sol.stack_cov("x")[i]
                devs[solver][f"{name}/robot{i}"] = {"means": _dev(x_map, xs), "covariances": _dev(cov_map, Ps),
                                                   "covariances_relative": _dev(cov_map, Ps) / np.abs(Ps).max()}
            naive_dev[f"{name}/robot{i}"] = _dev(naive_filterpy_rts(run)[0], sols["gtsam"].stack("x")[i])
    worst = max(max(d["means"], d["covariances"]) for per in devs.values() for d in per.values())
    return [
        Claim("T1-rts", "With inputs known and a measurement at every step (full-state and position-only "
              "sensors), MAP means and marginal covariances of x equal Kalman filter + RTS smoother", "must-hold",
              worst, TOL, len(devs["gbp"]), devs),
        Claim("T1-filterpy-naive", "filterpy's rts_smoother equals the MAP (it ignores B u: filterpy issue "
              "#164)", "must-fail", max(naive_dev.values()), TOL, len(naive_dev),
              {"max_abs_deviation_per_case": naive_dev}),
    ]


def _loop_settings(spec: Spec, window: int, **options):
    """The closed-loop GBP controller verify runs: converged each step, ``sweep`` for tracking specs and
    ``cluster`` for planning specs (as the studies)."""
    from unigbp_bench.control import LoopSettings

    return LoopSettings(window=min(window, spec.horizon), schedule="cluster" if spec.mode == "planning" else "sweep",
                        **options)


def _closed_loop_cases(cases: Cases) -> dict[str, Spec]:
    """Short closed-loop runs (20 control steps): every spec with a full-state sensor, a position-only
    sensor, and a position-only sensor measuring every third step."""
    out = {}
    for name, spec in {**cases.shipped, **cases.random}.items():
        short = dataclasses.replace(spec, duration=20 * spec.dt)
        out[f"{name}/full-state"] = short
        out[f"{name}/position"] = position_sensor(short)
        out[f"{name}/position/period-3"] = dataclasses.replace(position_sensor(short), measurement_period=3)
    return out


def t1_closed_loop_claims(cases: Cases) -> list[Claim]:
    from unigbp_bench.control import kalman_replay, run_controller
    from unigbp_bench.settings import CommsSettings

    devs, ablation, full = {}, {}, {}
    for name, spec in _closed_loop_cases(cases).items():
        run = run_controller(spec, "gbp", _loop_settings(spec, 15), seed=0)
        devs[name] = _dev(run.x_filt, kalman_replay(spec, run.u, run.z))
        if name.endswith("/position"):
            old = run_controller(spec, "gbp", _loop_settings(spec, 15, carry="belief"), seed=0)
            ablation[name] = _dev(old.x_filt, kalman_replay(spec, old.u, old.z))
            whole = run_controller(spec, "gbp", _loop_settings(spec, 15, policy="full"), seed=0)
            full[name] = _dev(whole.x_est, kalman_replay(spec, whole.u, whole.z))
        if name.startswith(("exp3", "random-planning")) and name.endswith("/full-state"):
            s = _loop_settings(spec, 15, comms=CommsSettings(radius=10.0), iters=3)
            s = dataclasses.replace(s, schedule="robots")
            run = run_controller(spec, "gbp", s, seed=0)
            devs[f"{name}/distributed"] = _dev(run.x_filt, kalman_replay(spec, run.u, run.z))
    return [
        Claim("T1-closed-loop", "In closed loop (receding window, centralised and distributed; full-state and "
              "position-only sensors, measurements every step or every third), the GBP controller's estimate "
              "from the past equals a Kalman filter (filterpy) fed the run's own inputs and measurements, at every "
              "control step", "must-hold", max(devs.values()), TOL, len(devs),
              {"max_abs_deviation_per_case": devs, "full_policy_estimate_vs_kf": full,
               "note": "the full policy (one graph over the run) has no carry-over: its belief of x_k at step k "
               "holds the future control costs too; full_policy_estimate_vs_kf is max |x_est - x_k|k| per case"}),
        Claim("T1-closed-loop-belief-carry", "The ablation that carries the window's belief of x_1 "
              "(LoopSettings(carry=\"belief\"), control costs included) is also a Kalman filter", "must-fail",
              max(ablation.values()), TOL, len(ablation), {"max_abs_deviation_per_case": ablation,
                                                           "note": "max |x_filt - KF x_k|k| per case"}),
    ]


# --------------------------------------------------------------------------------------------
# T2: control = finite-horizon LQR
# --------------------------------------------------------------------------------------------


def _lqr_inputs(spec: Spec, lqr_of_robot) -> np.ndarray:
    """LQR inputs of every robot from the optimal start under the spec's start prior."""
    W_s = spec.weights.sigma_start ** -2 * np.eye(spec.n)
    out = []
    for i, rob in enumerate(spec.robots):
        lqr = lqr_of_robot(i)
        out.append(lqr.rollout(lqr.optimal_start(rob.start, W_s))[1])
    return np.array(out)


def t2_claims(cases: Cases) -> list[Claim]:
    soft = {"gbp": {}, "gtsam": {}}
    for name, spec0 in cases.tracking().items():
        for sd in (spec0.weights.sigma_dynamics, 1e-3, 0.3, 3.0):
            spec = _with(spec0, sigma_dynamics=sd)
            g = compile_spec(spec)
            u_lqr = _lqr_inputs(spec, lambda i, s=spec: spec_lqr(s, i, soft=True))
            soft["gbp"][f"{name}/sigma_dyn={sd:g}"] = _dev(solve_gbp(g, covariances=False).stack("u"), u_lqr)
            soft["gtsam"][f"{name}/sigma_dyn={sd:g}"] = _dev(solve_gtsam(g, spec=spec, covariances=False).stack("u"),
                                                             u_lqr)
    hard = {"gtsam": {}, "gbp_sigma_dynamics_1e-5": {}}
    for name, spec in cases.tracking().items():
        u_lqr = _lqr_inputs(spec, lambda i, s=spec: spec_lqr(s, i, soft=False))
        hard["gtsam"][name] = _dev(solve_gtsam(compile_spec(spec), spec=spec, hard_dynamics=True, covariances=False)
                                   .stack("u"), u_lqr)
        near = compile_spec(_with(spec, sigma_dynamics=1e-5))
        hard["gbp_sigma_dynamics_1e-5"][name] = _dev(solve_gbp(near, covariances=False).stack("u"), u_lqr)
    spec = cases.shipped["exp1"]
    K_inf = dlqr_gain(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R)
    series = {}
    for N in (5, 10, 20, 50, 100, 200, 400):
        lqr = finite_horizon_lqr(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R, spec.weights.S,
                                 np.zeros((N + 1, spec.n)))
        series[N] = _dev(lqr.K[0], K_inf)
    w_soft = max(max(v.values()) for v in soft.values())
    return [
        Claim("T2-lqr-soft", "Tracking mode, no measurements: the MAP inputs equal the finite-horizon "
              "tracking LQR with the dynamics residual as a second input weighted sigma_dynamics^-2, for "
              "any sigma_dynamics", "must-hold", w_soft, TOL, len(soft["gbp"]), soft),
        Claim("T2-lqr-hard", "With hard dynamics (GTSAM noiseModel.Constrained) the MAP inputs equal the "
              "plain finite-horizon LQR", "must-hold", max(hard["gtsam"].values()), TOL, len(hard["gtsam"]),
              {**hard, "note": "GBP has no hard constraints; its row is sigma_dynamics = 1e-5 "
               "(soft), shown for scale, not part of ok"}),
        Claim("T2-dlqr-limit", "As N grows the first finite-horizon gain tends to python-control's dlqr "
              "gain (exp1 weights)", "report", max(series.values()), None, len(series),
              {"max_abs_gain_difference_by_N": series,
               "note": "max_abs_deviation = the largest gap (the shortest N); value = the gap at the longest N"},
              value=series[max(series)], unit=f"max |K_0(N) - K_dlqr| at N = {max(series)}",
              deviation_label=f"at N = {min(series)}"),
    ]


# --------------------------------------------------------------------------------------------
# T3: the paper's own graph (eq. 25)
# --------------------------------------------------------------------------------------------


def paper_eq25_graph(spec: Spec) -> Graph:
    """The paper's eq. (25) graph: r_k tied to x_k by Q (all k) and to ref_k by Q (k < N), S at N.

    Built directly on the IR (not by the spec compiler): start, dynamics, effort as usual.
    """
    n, m, N, R = spec.n, spec.m, spec.horizon, spec.n_robots
    w = spec.weights
    g = Graph()
    ks = np.arange(N + 1)
    g.layout = Layout(robots=R, steps={"x": tuple(range(N + 1)), "u": tuple(range(N)), "r": tuple(range(N + 1))},
                      horizon=N, mode="paper-eq25")
    refs = np.array([rob.reference(spec.dt * ks) for rob in spec.robots])
    for i in range(R):
        for k in ks:
            g.add_variable(i, "x", int(k), n, init=refs[i, k])
        for k in ks[:-1]:
            g.add_variable(i, "u", int(k), m)
        for k in ks:
            g.add_variable(i, "r", int(k), n, init=refs[i, k])
    X = np.array([[g.id(i, "x", int(k)) for k in ks] for i in range(R)])
    U = np.array([[g.id(i, "u", int(k)) for k in ks[:-1]] for i in range(R)])
    Rv = np.array([[g.id(i, "r", int(k)) for k in ks] for i in range(R)])
    g.add_batch(fac.start(n), X[:, 0], w.sigma_start ** -2 * np.eye(n),
                b=np.array([rob.start for rob in spec.robots]))
    g.add_batch(fac.dynamics(spec.A_d, spec.B_d), np.stack([X[:, :-1], U, X[:, 1:]], -1).reshape(-1, 3),
                w.sigma_dynamics ** -2 * np.eye(n), b=np.zeros((U.size, n)))
    g.add_batch(fac.effort(m), U.reshape(-1), w.R, b=np.zeros((U.size, m)))
    g.add_batch(fac.plan_tracking(n), np.stack([X, Rv], -1).reshape(-1, 2), w.Q, b=np.zeros((X.size, n)))
    W_ref = np.broadcast_to(w.Q, (R, N + 1, n, n)).copy()
    W_ref[:, -1] = w.S
    g.add_batch(fac.reference_prior(n), Rv.reshape(-1), W_ref.reshape(-1, n, n), b=refs.reshape(-1, n))
    return g


def t3_claims(cases: Cases) -> list[Claim]:
    corrected = {"gbp": {}, "gtsam": {}}
    literal = {}
    for name, spec in cases.tracking().items():
        g = paper_eq25_graph(spec)
        Q, S = spec.weights.Q, spec.weights.S
        Q_eff = 0.5 * Q  # (Q^-1 + Q^-1)^-1
        S_eff = np.linalg.solve(np.linalg.solve(Q, np.eye(spec.n)) + np.linalg.solve(S, np.eye(spec.n)),
                                np.eye(spec.n))  # (Q^-1 + S^-1)^-1
        u_fixed = _lqr_inputs(spec, lambda i, s=spec, Qe=Q_eff, Se=S_eff: spec_lqr(s, i, Q=Qe, S=Se))
        u_paper = _lqr_inputs(spec, lambda i, s=spec: spec_lqr(s, i))
        # the eq. (25) graph is built on the IR by hand (no spec window): GTSAM solves that IR
        sols = {"gbp": solve_gbp(g, covariances=False), "gtsam": solve_gtsam_ir(g, covariances=False)}
        for solver, sol in sols.items():
            corrected[solver][name] = _dev(sol.stack("u"), u_fixed)
        literal[name] = _dev(sols["gtsam"].stack("u"), u_paper)
    return [
        Claim("T3-corrected", "The MAP of the paper's eq. (25) graph equals LQR with tracking weight Q/2 "
              "for k < N and (Q^-1 + S^-1)^-1 at k = N", "must-hold",
              max(max(v.values()) for v in corrected.values()), TOL, len(corrected["gbp"]), corrected),
        Claim("T3-paper-literal", "The MAP of the paper's eq. (25) graph equals LQR with Q and S (the paper's "
              "eq. 28)", "must-fail", max(literal.values()), TOL, len(literal),
              {"max_abs_input_gap_per_case": literal, "paper_geometry_gap": literal["exp1"]}),
    ]


# --------------------------------------------------------------------------------------------
# T4: joint estimation + control is not "KF, then LQR"
# --------------------------------------------------------------------------------------------


def t4_claims(cases: Cases) -> list[Claim]:
    spec0 = _with(cases.shipped["exp1"], horizon=50, sigma_measurement=1e-5, sigma_start=0.05)
    rob = spec0.robots[0]
    rng = np.random.default_rng(3)
    prior_mean = rob.start + np.array([0.05, -0.05, 0.02, 0.0])  # the belief from the past
    series, by_solver = {}, {"gbp": {}, "gtsam": {}}
    for std in (1.0, 0.3, 0.1, 0.03, 0.01, 3e-3, 1e-3):
        spec = _with(spec0, measurement_std=std)
        Q_proc, R_meas, P0 = spec_noise(spec)
        z0 = rob.start + rng.multivariate_normal(np.zeros(spec.n), R_meas)
        z = np.zeros((spec.n_robots, spec.horizon + 1, spec.n))
        mask = np.zeros(z.shape[:2], bool)
        z[0, 0], mask[0, 0] = z0, True
        starts = np.array([prior_mean] + [r.start for r in spec.robots[1:]])
        g = compile_spec(spec, starts=starts, measurements={"z": z, "mask": mask})
        # certainty equivalence: the KF update of the prior with z0, then the LQR from that estimate
        x_hat = prior_mean + P0 @ np.linalg.solve(P0 + R_meas, z0 - prior_mean)
        u_ce = spec_lqr(spec, 0).policy(0, x_hat)[:spec.m]
        gaps = {}
        for solver, sol in (("gbp", solve_gbp(g, covariances=False)),
                            ("gtsam", solve_gtsam(g, spec=spec, covariances=False))):
            gaps[solver] = float(np.linalg.norm(sol.value(0, "u", 0) - u_ce))
            by_solver[solver][f"{1 / std ** 2:.3g}"] = gaps[solver]
        series[f"{1 / std ** 2:.3g}"] = gaps["gtsam"]
    precisions = sorted(series, key=float)
    return [Claim("T4-joint-gap", "Joint estimation + control MAP: |u_0(joint) - u_0(KF estimate, then LQR)| "
                  "as the measurement precision grows (exp1 robot 1, N = 50, a 5 cm prior error)", "report",
                  max(v for per in by_solver.values() for v in per.values()), None, len(series),
                  {"gap_by_measurement_precision": by_solver,
                   "note": "max_abs_deviation = the largest gap over precisions and solvers; value = the GTSAM "
                   "gap at the lowest precision; it shrinks as precision grows"},
                  value=series[precisions[0]], unit=f"m/s^2, |du_0| at precision {precisions[0]} (1/m^2)",
                  deviation_label="largest over precisions and solvers")]


def t4_closed_loop_claims(cases: Cases) -> list[Claim]:
    from unigbp_bench.control import run_controller

    base = dataclasses.replace(cases.shipped["exp1"], duration=10.0)
    per_sensor = {}

    def rms(a, b, cols):
        return float(np.sqrt(np.mean(np.sum((a[..., cols] - b[..., cols]) ** 2, axis=-1))))
    pos, vel = slice(0, 2), slice(2, 4)
    for sensor, spec in (("full-state", base), ("position", position_sensor(base))):
        runs = {"gbp": run_controller(spec, "gbp", _loop_settings(spec, 50), seed=0),
                "gbp carry=belief (ablation)": run_controller(spec, "gbp", _loop_settings(spec, 50, carry="belief"),
                                                              seed=0),
                "gbp full policy": run_controller(spec, "gbp", _loop_settings(spec, 50, policy="full"), seed=0),
                "kf+lqr": run_controller(spec, "lqr", _loop_settings(spec, 50), seed=0)}
        rows = {}
        for label, run in runs.items():
            row = {"tracking_rmse": rms(run.x_true, run.ref, pos),
                   "position_estimate_rmse": rms(run.x_est, run.x_true, pos),
                   "velocity_estimate_rmse": rms(run.x_est, run.x_true, vel)}
            if run.x_filt is not None:  # receding GBP: what it acts on vs its filtered estimate
                row["acted_vs_filtered_max"] = _dev(run.x_est, run.x_filt)
                row["acted_vs_filtered_rms"] = rms(run.x_est, run.x_filt, slice(None))
            rows[label] = row
        kf = rows["kf+lqr"]
        for row in rows.values():
            row["tracking_rmse_over_kf_lqr"] = row["tracking_rmse"] / kf["tracking_rmse"]
            row["velocity_estimate_rmse_over_kf"] = row["velocity_estimate_rmse"] / kf["velocity_estimate_rmse"]
        per_sensor[sensor] = rows
    gap = max(r["gbp"]["acted_vs_filtered_max"] for r in per_sensor.values())
    ratio = per_sensor["position"]["gbp"]["tracking_rmse_over_kf_lqr"]
    return [Claim("T4-closed-loop", "In closed loop (exp1, 10 s, receding N = 50, seed 0), how far the window belief "
                  "of x_k that GBP acts on is from its filtered estimate, and what it costs in tracking RMSE against "
                  "KF + LQR on the same noise, per sensor model; with the ablation and the full policy beside it",
                  "report", gap, None, len(per_sensor),
                  {"per_sensor": per_sensor,
                   "note": "max_abs_deviation = max |window belief of x_k - filtered x_k| over steps, states and "
                   "sensors; value = GBP's tracking RMSE over KF + LQR's with the position-only sensor"},
                  value=ratio, unit="tracking RMSE GBP / KF+LQR, position-only sensor",
                  deviation_label="max |window belief of x_k - filtered x_k|")]


# --------------------------------------------------------------------------------------------
# T5: distributed GBP (the robots as a team on a network)
# --------------------------------------------------------------------------------------------

T5_TOL = 1e-9
T5_SIZES = (2, 4, 8, 16, 32, 64, 128)


def t5_claims(cases: Cases) -> list[Claim]:
    from unigbp_bench.settings import CommsSettings
    from unigbp_bench.solvers.distributed import DistributedGBP, neighbour_pairs, solve_distributed
    from unigbp_bench.studies import comms as study

    tight = {"tol": 1e-12, "max_iters": 5000, "covariances": False}
    # (a) ideal network: the distributed fixed point is the centralised one and GTSAM's
    equal, detail = {}, {}
    rng = np.random.default_rng(20240605)
    graphs = {name: (compile_spec(spec), spec) for name, spec in cases.shipped.items()}
    for s in range(2):
        spec = random_spec(rng, robots=2 + s, mode="planning", horizon=int(rng.integers(8, 16)), collisions=True)
        graphs[f"random-planning-collisions-{s}"] = (compile_spec(spec), spec)
    for name, (g, spec) in graphs.items():
        dist, rep = solve_distributed(g, **tight)
        central = solve_gbp(g, schedule="robots", **tight)
        ref = solve_gtsam(g, spec=spec, covariances=False, tol=1e-13, max_iters=500)
        row = {"distributed_vs_central": _dev(dist.values, central.values),
               "distributed_vs_gtsam": _dev(dist.values, ref.values), "iterations": dist.iterations,
               "converged": dist.converged, "external_messages": rep["total_messages_external"]}
        equal[f"{name}/central"] = row["distributed_vs_central"]
        if name.startswith("random"):
            # the hinge is non-convex: GTSAM may stop in another local minimum; the reference is the
            # graph with the hinges linearised at GTSAM's solution (one MAP)
            frozen = g.linearised(ref.values)
            fd, _ = solve_distributed(frozen, **tight)
            row["frozen_distributed_vs_gtsam"] = _dev(fd.values, solve_gtsam_ir(frozen, covariances=False).values)
            equal[f"{name}/gtsam-frozen-hinges"] = row["frozen_distributed_vs_gtsam"]
        else:
            equal[f"{name}/gtsam"] = row["distributed_vs_gtsam"]
        if not dist.converged:
            equal[f"{name}/central"] = float("inf")
        detail[name] = row
    # (b) local communication: nothing crosses the radius, an isolated robot sends nothing
    spec = study.circle_swap_spec(16)
    starts = np.array([r.start[:2] for r in spec.robots])
    positions = starts.copy()
    positions[0] += 100.0  # robot 0 is out of everyone's range
    crossing, local = 0, {}
    for radius in (2.5, 5.0, 10.0):
        for faults in ({}, {"failure_rate": 0.3, "drop_probability": 0.2, "delay": 1}):
            comms = CommsSettings(radius=radius, **faults)
            g = compile_spec(spec, collision_pairs=neighbour_pairs(starts, np.inf, spec.horizon))
            eng = DistributedGBP(g, comms=comms, positions=positions)
            eng.solve(max_iters=10, tol=0.0, covariances=False, raise_on_divergence=False)
            rep = eng.report()
            d = np.linalg.norm(positions[:, None] - positions[None], axis=-1)
            beyond = int(rep["pair_messages"][d > radius].sum())
            isolated = int(rep["messages_external"][rep["neighbours"] == 0].sum())
            crossing += beyond + isolated
            local[f"radius={radius:g}/{'faults' if faults else 'ideal'}"] = {
                "messages_beyond_radius": beyond, "messages_from_robots_without_neighbours": isolated,
                "messages_within_radius": int(rep["pair_messages"][d <= radius].sum()),
                "robots_without_neighbours": int(np.sum(rep["neighbours"] == 0))}
    # (c) bounded communication: external bytes per robot per outer step vs team size, fixed density
    per_robot = {}
    for R in T5_SIZES:
        spec = study.circle_swap_spec(R, min_circle=0.0)
        starts = np.array([r.start[:2] for r in spec.robots])
        g = compile_spec(spec, collision_pairs=neighbour_pairs(starts, study.RADIUS, spec.horizon))
        eng = DistributedGBP(g, comms=CommsSettings(radius=study.RADIUS))
        eng.solve(max_iters=3, tol=0.0, covariances=False, raise_on_divergence=False)
        rep = eng.report()
        per_robot[R] = {"bytes_per_robot_step": rep["total_bytes_external"] / (R * rep["steps"]),
                        "max_bytes_per_robot_step": rep["max_bytes_external"] / rep["steps"],
                        "neighbours_mean": float(rep["neighbours"].mean())}
    sizes = np.array(T5_SIZES, dtype=float)
    b = np.array([per_robot[R]["bytes_per_robot_step"] for R in T5_SIZES])
    slope = float(np.polyfit(np.log(sizes), np.log(b), 1)[0])
    big = sizes >= 8
    slope_big = float(np.polyfit(np.log(sizes[big]), np.log(b[big]), 1)[0])
    # (d) dropout: min distance in closed loop and the first window's error against GTSAM vs gamma
    base = study.circle_swap_spec(study.BASE_ROBOTS)
    drop = {}
    for gamma in study.GAMMAS:
        run = study.one_run(base, gamma, study.RADIUS, seed=0)
        curve = study.window_error(base, dataclasses.replace(base.comms, failure_rate=gamma, radius=study.RADIUS))
        drop[f"{gamma:g}"] = {"min_distance": run["min_distance"], "collisions": run["collisions"],
                              "window_error_vs_gtsam": float(curve["error"][-1]),
                              "bytes_external_per_robot_step": run["bytes_external_per_robot_step"]}
    return [
        Claim("T5-distributed-equals-central", "With gamma = 0, unlimited radius and no delay the distributed "
              "fixed point equals centralised GBP and GTSAM", "must-hold", max(equal.values()), T5_TOL, len(equal),
              {"max_abs_deviation_per_case": equal, "runs": detail,
               "note": "random specs with hinges: GTSAM may stop in another local minimum of the non-convex "
               "energy, so GTSAM is compared on the graph with the hinges linearised at its solution"}),
        Claim("T5-local-communication", "No external message between robots farther apart than the radius; a "
              "robot with no neighbour sends none (16-robot circle swap, one robot moved 100 m away, with and "
              "without faults)", "must-hold", float(crossing), 0.0, len(local), {"per_case": local}),
        Claim("T5-bounded-communication", "External bytes per robot per outer step stay flat as the team grows "
              f"at fixed density (circle swap, spacing {study.SPACING:g} m, radius {study.RADIUS:g} m, "
              f"{T5_SIZES[0]}..{T5_SIZES[-1]} robots): the fitted log-log slope", "report", slope, None,
              len(per_robot), {"per_team_size": per_robot, "slope_all": slope, "slope_8_and_more": slope_big,
                               "note": "max_abs_deviation = the slope of log(bytes per robot per step) against "
                               "log(robots); 0 is flat, 1 would be all-to-all"},
              value=slope, unit="log-log slope of bytes per robot per outer step against team size (0: flat)"),
        Claim("T5-dropout", f"Minimum distance in closed loop and the first window's error against GTSAM as the "
              f"failure rate gamma grows ({study.BASE_ROBOTS}-robot circle swap)", "report",
              drop[f"{study.GAMMAS[-1]:g}"]["window_error_vs_gtsam"], None, len(drop),
              {"per_gamma": drop, "note": "max_abs_deviation = the window error at the largest gamma; the "
               "window's hinges are linearised at GTSAM's solution (one MAP)"},
              value=drop[f"{study.GAMMAS[-1]:g}"]["window_error_vs_gtsam"],
              unit=f"first window's max |x_GBP - x_GTSAM| at gamma = {study.GAMMAS[-1]:g}"),
    ]


# --------------------------------------------------------------------------------------------
# the runner
# --------------------------------------------------------------------------------------------

STAGES = (("T0 backend agreement", t0_claims), ("T1 estimation = RTS", t1_claims),
          ("T1 in closed loop", t1_closed_loop_claims), ("T2 control = LQR", t2_claims),
          ("T3 the paper's graph", t3_claims), ("T4 joint gap", t4_claims),
          ("T4 in closed loop", t4_closed_loop_claims), ("T5 distributed", t5_claims))


def _stage_claims(index: int, cases: Cases) -> list[Claim]:
    """The claims of ``STAGES[index]`` (one task of the executor)."""
    return STAGES[index][1](cases)


def run_claims(seeds: int = 2, progress: bool = True, executor: str = "local", jobs: int = 1,
               scheduler: str | None = None) -> list[Claim]:
    """Every stage's claims; the stages are independent tasks of :func:`unigbp_bench.executor.run_tasks`
    (by default one after the other in this process)."""
    from unigbp_bench.executor import run_tasks

    cases = Cases(seeds)
    outcomes = run_tasks(_stage_claims, [(i, cases) for i in range(len(STAGES))], executor=executor, jobs=jobs,
                         scheduler=scheduler, retries=0, desc="verify", progress=progress)
    claims = []
    for (label, _stage), o in zip(STAGES, outcomes, strict=True):
        if not o.ok:
            raise RuntimeError(f"verify: {label}: {o.error}")
        claims += o.value
    return claims


VERDICTS = {("must-hold", True): "holds", ("must-hold", False): "FAILS",
            ("must-fail", True): "fails, as stated", ("must-fail", False): "HOLDS (stated to fail)",
            ("report", True): "reported", ("report", False): "not finite"}


def claim_rows(claims: list[Claim]) -> list[dict]:
    """One table row per claim: its verdict and its figure, with what that figure is.

    A must-hold or must-fail claim's figure is its largest absolute deviation, judged against the
    tolerance; a report claim's is its headline value (``unit``), with the deviation beside it where
    the claim has one (``deviation_label``).
    """
    rows = []
    for c in claims:
        solvers = [k for k in ("gbp", "gtsam") if k in c.detail]
        per = "; ".join(f"{s}: {_worst(c.detail[s]):.2e}" for s in solvers)
        if c.id.startswith("T0") and c.kind == "must-hold":
            per = "gbp vs gtsam"
        if c.kind == "report" and c.value is not None:
            figure, what = c.value, c.unit
            if c.deviation_label:
                what += f"; {c.deviation_label}: {tables.fmt(float(c.max_abs_deviation), 3)}"
        else:
            figure, what = c.max_abs_deviation, "max abs deviation" + (" (must exceed the tolerance)"
                                                                      if c.kind == "must-fail" else "")
        rows.append({"id": c.id, "kind": c.kind, "verdict": VERDICTS[(c.kind, c.ok)], "figure": figure,
                     "what the figure is": what, "tolerance": "-" if c.tolerance is None else c.tolerance,
                     "cases": c.cases, "by solver": per or "-"})
    return rows


def _worst(d) -> float:
    if isinstance(d, dict):
        return max((_worst(v) for v in d.values()), default=0.0)
    return float(d)


def _error_curves(path: Path):
    """GBP's error against the GTSAM solution per iteration and schedule on exp1: positions (m) and
    inputs (m/s²) in two panels."""
    from unigbp_bench.studies.figures import DPI, figure_style

    spec = load_spec("exp1")
    g = compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    offs = g.offsets
    cols = {kind: (offs[g.ids(kind)[g.ids(kind) >= 0]][:, None] + np.arange(2)).ravel() for kind in ("x", "u")}

    def part(values, kind):  # the first two components (position; input) of every variable of a kind
        return np.asarray(values)[cols[kind]]

    with figure_style() as plt:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharex=True)
        for schedule, style in (("flood", {"ls": "-", "lw": 2.6}), ("sweep", {"ls": "--", "marker": "o", "lw": 1.2})):
            err = {"p": [], "u": []}

            def record(it, mu, err=err):
                err["p"].append(_dev(part(mu, "x"), part(ref.values, "x")))
                err["u"].append(_dev(part(mu, "u"), part(ref.values, "u")))

            solve_gbp(g, schedule=schedule, tol=1e-13, max_iters=400, covariances=False, callback=record)
            for ax, key in zip(axes, ("p", "u"), strict=True):
                ax.semilogy(np.arange(1, len(err[key]) + 1), np.maximum(err[key], 1e-16), label=schedule, **style)
        for ax, what in zip(axes, ("max |p_GBP - p_GTSAM| (m)", "max |u_GBP - u_GTSAM| (m/s²)"), strict=True):
            ax.axhline(TOL, color="k", ls=":", lw=1, label=f"tolerance {TOL:g}")
            ax.set(xlabel="iteration (sweep: one forward-backward pass)", ylabel=what)
        axes[0].set_title("positions")
        axes[1].set_title("inputs")
        axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.suptitle("exp1 (N = 200, 2 robots): GBP error against GTSAM by schedule")
        fig.tight_layout()
    atomic_savefig(fig, path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def _series_figure(claims: list[Claim], path: Path):
    from unigbp_bench.studies.figures import DPI, figure_style

    c2 = next(c for c in claims if c.id == "T2-dlqr-limit")
    c4 = next(c for c in claims if c.id == "T4-joint-gap")
    with figure_style() as plt:
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
        s2 = c2.detail["max_abs_gain_difference_by_N"]
        a.loglog([int(k) for k in s2], list(s2.values()), "o-", label="exp1 weights")
        a.margins(0.08)  # keep the end points (N = 5 included) inside the axes
        a.set_xlabel("horizon N (steps)")
        a.set_ylabel("max |K_0(N) - K_dlqr|\n(gain entries, 1/s² and 1/s)")
        a.set_title("T2: the first gain tends to dlqr")
        a.legend()
        gaps = c4.detail["gap_by_measurement_precision"]
        for solver, s4 in sorted(gaps.items(), key=lambda kv: kv[0] != "gtsam"):  # the reference wide, below
            style = {"ls": "-", "marker": "o", "lw": 2.6, "ms": 7} if solver == "gtsam" else \
                {"ls": "--", "marker": "x", "lw": 1.2, "ms": 7}
            b.loglog([float(k) for k in s4], list(s4.values()), label=solver, **style)
        b.set_xlabel("measurement precision, 1 / std² (1/m²)")
        b.set_ylabel("|u_0 joint - u_0 KF+LQR| (m/s²)")
        b.set_title("T4: joint MAP vs certainty equivalence")
        b.margins(0.08)
        b.legend()
        fig.tight_layout()
    atomic_savefig(fig, path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


WALKTHROUGH = {
    "T0": "**T0, backend agreement.** The linear part of every graph is one sparse SPD system that GTSAM "
          "solves exactly. GBP passes messages until its belief means stop changing; on trees (no collision "
          "factors) it is exact, covariances included. On loopy graphs only the means are guaranteed.",
    "T1": "**T1, estimation.** Clamp the inputs, drop the control costs, put a measurement on every step: "
          "the graph is a linear-Gaussian state-space model and its MAP is the Kalman filter followed by "
          "the RTS smoother, with the full state measured and with positions only (C = [I_2 0]). filterpy's own "
          "smoother drops B u and is wrong here. In closed loop the receding controller carries the message from "
          "the past into each window (x_k's belief from its start prior and measurement, sent through the dynamics "
          "with the applied input): its estimate is the Kalman filter's at every step. Carrying the window's belief "
          "instead (the ablation) counts the window's control costs again in every window, and is not.",
    "T2": "**T2, control.** Without measurements the tracking graph's MAP inputs are the finite-horizon LQR's. "
          "Soft dynamics are a second input with weight sigma_dynamics^-2; hard dynamics the plain LQR.",
    "T3": "**T3, the paper's own graph.** Eq. (25) ties r_k to x_k by Q and to the reference by Q: "
          "marginalising r halves the weight. The corrected weights hold to solver precision; the paper's "
          "literal eq. (28) does not.",
    "T4": "**T4, one window for estimation and control.** The tracking costs also pull the state estimate, so "
          "the joint MAP is not 'KF, then LQR'; the gap shrinks as measurements grow precise. In closed loop the "
          "controller acts on that window belief: T4-closed-loop measures how far it is from the filtered estimate "
          "and what it costs against KF + LQR on the same noise.",
    "T5": "**T5, distributed GBP.** The robots run the graph as a team: each owns its variables and factors (a "
          "factor between two robots belongs to the lower-index one), solves its own chain exactly and exchanges "
          "messages with the robots within its radius. On an ideal network that is the centralised schedule; "
          "messages stay local, their volume per robot does not grow with the team, and failures cost safety.",
}


def write_outputs(claims: list[Claim], out: Path) -> None:
    out = Path(out)
    from unigbp_bench.cache import cache_key
    from unigbp_bench.studies.figures import figures_up_to_date, record_figures

    doc = json.dumps({"claims": [c.as_dict() for c in claims]}, indent=2)
    atomic_write_text(out / "verify.json", doc)
    # the figures are drawn again only when the claims or the code changed (a rerun reads them)
    key = cache_key("verify-figures", {"claims": doc})
    figs, key_file = [out / "verify_gbp_error.png", out / "verify_series.png"], out / ".cache" / "verify-figures.key"
    if not figures_up_to_date(figs, key_file, key):
        _error_curves(figs[0])
        _series_figure(claims, figs[1])
        record_figures(key_file, key)
    rows = claim_rows(claims)
    md = ["# Theorem 1, claim by claim", "",
          "Generated by `unigbp-bench verify`. Each claim of docs/model.md section 5 is checked on the shipped "
          "specs and on random specs: `must-hold` claims pass when the largest deviation is within the "
          "tolerance, for GBP and for GTSAM; `must-fail` claims pass when the statement is shown false; "
          "`report` claims are measured series.", "", tables.markdown(rows, digits=3), ""]
    for key, text in WALKTHROUGH.items():
        md += [text, ""]
        for c, row in zip(claims, rows, strict=True):
            if c.id.startswith(key):
                tol = "" if c.tolerance is None else f" (tolerance {c.tolerance:g})"
                what = row["what the figure is"]
                md.append(f"- `{c.id}`: {c.statement}. {what[:1].upper() + what[1:]}: "
                          f"{tables.fmt(float(row['figure']), 3)}{tol}, over {c.cases} cases: **{row['verdict']}**.")
        if key == "T0":
            md += ["", "![GBP error per iteration](verify_gbp_error.png)"]
        if key == "T4":
            md += ["", "![T2 gain limit and T4 gap](verify_series.png)"]
        md.append("")
    md.append("Full numbers per case and solver: [verify.json](verify.json).")
    atomic_write_text(out / "verify.md", "\n".join(md) + "\n")


def cached_claims(out: Path, seeds: int = 2, progress: bool = True, **executor_options) -> list[Claim]:
    """:func:`run_claims`, or the stored claims of an earlier run with the same specs, seeds and code
    (:mod:`unigbp_bench.cache`: the key hashes the package source; numbers and keys keep their types)."""
    from unigbp_bench.cache import cached

    inputs = {"specs": [load_spec(n).fingerprint() for n in ("exp1", "exp2", "exp3")], "seeds": seeds}
    raw = cached(Path(out) / ".cache", "verify", inputs,
                 lambda: [dataclasses.asdict(c) for c in run_claims(seeds, progress, **executor_options)])
    return [Claim(**{k: v for k, v in c.items() if k != "ok"}) for c in raw]


def run_verify(out: Path, seeds: int = 2, progress: bool = True, **executor_options) -> int:
    """Run every claim, print the table, write the outputs; 0 when every claim is ok.

    ``executor_options``: ``executor``, ``jobs``, ``scheduler`` of :func:`run_claims`."""
    claims = cached_claims(out, seeds, progress, **executor_options)
    write_outputs(claims, out)
    print(tables.markdown(claim_rows(claims), digits=3))
    failed = [c.id for c in claims if not c.ok]
    print(f"wrote {Path(out) / 'verify.md'} and verify.json")
    if failed:
        print("claims not ok: " + ", ".join(failed))
        return 1
    return 0
