"""T1, estimation: with the inputs known and no control costs the MAP is the Kalman filter followed by
the RTS smoother (full-state and position-only sensors), and filterpy's own smoother is not; in
closed loop the receding GBP controller's estimate from the past is the Kalman filter's at every
step, and the ablation carrying the window's belief is not.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.baselines.kalman import kalman_filter, naive_filterpy_rts, rts_smoother, spec_noise
from unigbp_bench.graph import compile_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.spec import Spec
from unigbp_bench.studies.verify.claims import (
    TOL,
    Cases,
    Claim,
    deviation,
    loop_settings,
    position_sensor,
    simulate_measurements,
)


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
                devs[solver][f"{name}/robot{i}"] = {"means": deviation(x_map, xs),
                                                   "covariances": deviation(cov_map, Ps),
                                                   "covariances_relative": deviation(cov_map, Ps) / np.abs(Ps).max()}
            naive_dev[f"{name}/robot{i}"] = deviation(naive_filterpy_rts(run)[0], sols["gtsam"].stack("x")[i])
    worst = max(max(d["means"], d["covariances"]) for per in devs.values() for d in per.values())
    return [
        Claim("T1-rts", "With inputs known and a measurement at every step (full-state and position-only "
              "sensors), MAP means and marginal covariances of x equal Kalman filter + RTS smoother", "must-hold",
              worst, TOL, len(devs["gbp"]), devs),
        Claim("T1-filterpy-naive", "filterpy's rts_smoother equals the MAP (it ignores B u: filterpy issue "
              "#164)", "must-fail", max(naive_dev.values()), TOL, len(naive_dev),
              {"max_abs_deviation_per_case": naive_dev}),
    ]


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
        run = run_controller(spec, "gbp", loop_settings(spec, 15), seed=0)
        devs[name] = deviation(run.x_filt, kalman_replay(spec, run.u, run.z))
        if name.endswith("/position"):
            old = run_controller(spec, "gbp", loop_settings(spec, 15, carry="belief"), seed=0)
            ablation[name] = deviation(old.x_filt, kalman_replay(spec, old.u, old.z))
            whole = run_controller(spec, "gbp", loop_settings(spec, 15, policy="full"), seed=0)
            full[name] = deviation(whole.x_est, kalman_replay(spec, whole.u, whole.z))
        if name.startswith(("exp3", "random-planning")) and name.endswith("/full-state"):
            s = loop_settings(spec, 15, comms=CommsSettings(radius=10.0), iters=3)
            s = dataclasses.replace(s, schedule="robots")
            run = run_controller(spec, "gbp", s, seed=0)
            devs[f"{name}/distributed"] = deviation(run.x_filt, kalman_replay(spec, run.u, run.z))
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
