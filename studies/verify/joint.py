"""T4, estimation and control in one window: the joint MAP's first input against certainty equivalence
(the Kalman update, then the LQR) as the measurement precision grows, and in closed loop how far the
window belief GBP acts on is from its filtered estimate and what that costs against KF + LQR.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.baselines.kalman import spec_noise
from unigbp_bench.baselines.lqr import spec_lqr
from unigbp_bench.graph import compile_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.studies.verify.claims import (
    Cases,
    Claim,
    deviation,
    loop_settings,
    position_sensor,
    with_weights,
)


def t4_claims(cases: Cases) -> list[Claim]:
    spec0 = with_weights(cases.shipped["exp1"], horizon=50, sigma_measurement=1e-5, sigma_start=0.05)
    rob = spec0.robots[0]
    rng = np.random.default_rng(3)
    prior_mean = rob.start + np.array([0.05, -0.05, 0.02, 0.0])  # the belief from the past
    series, by_solver = {}, {"gbp": {}, "gtsam": {}}
    for std in (1.0, 0.3, 0.1, 0.03, 0.01, 3e-3, 1e-3):
        spec = with_weights(spec0, measurement_std=std)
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
        runs = {"gbp": run_controller(spec, "gbp", loop_settings(spec, 50), seed=0),
                "gbp carry=belief (ablation)": run_controller(spec, "gbp", loop_settings(spec, 50, carry="belief"),
                                                              seed=0),
                "gbp full policy": run_controller(spec, "gbp", loop_settings(spec, 50, policy="full"), seed=0),
                "kf+lqr": run_controller(spec, "lqr", loop_settings(spec, 50), seed=0)}
        rows = {}
        for label, run in runs.items():
            row = {"tracking_rmse": rms(run.x_true, run.ref, pos),
                   "position_estimate_rmse": rms(run.x_est, run.x_true, pos),
                   "velocity_estimate_rmse": rms(run.x_est, run.x_true, vel)}
            if run.x_filt is not None:  # receding GBP: what it acts on vs its filtered estimate
                row["acted_vs_filtered_max"] = deviation(run.x_est, run.x_filt)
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
