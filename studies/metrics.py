"""The closed-loop metrics of docs/model.md, section 7: per robot of one run (:func:`metrics`, with the
planning metrics of :func:`planning_metrics`) and per controller over seeds (:func:`team_rows`)."""

from __future__ import annotations

import numpy as np

from unigbp_bench.control import MODULAR, Run
from unigbp_bench.spec import Spec

METRICS = ("rmse", "max_error", "iae", "total_effort", "avg_effort", "min_distance", "time_below_r_star",
           "estimate_rmse", "velocity_estimate_rmse", "seconds_per_step", "iterations_per_step", "plan_rmse",
           "path_length", "ldlj", "arrival_time", "collision_events")
TRACKING_METRICS = ("rmse", "max_error", "iae", "total_effort", "avg_effort", "estimate_rmse",
                    "velocity_estimate_rmse", "seconds_per_step", "iterations_per_step")
ITERATING = ("gbp", MODULAR)  # the controllers that iterate a solver each step (iterations_per_step)
ARRIVAL_TOL = 0.1  # m: a robot has arrived when it stays this close to its reference's resting end point


def planning_metrics(x: np.ndarray, plan: np.ndarray, ref: np.ndarray, dt: float) -> dict:
    """Planning metrics of one robot's executed path.

    Parameters
    ----------
    x, plan, ref : ndarray (K+1, n)
        True states, the states planned one step earlier (``Run.plan``) and the reference.
    dt : float
        Step (s).

    Returns
    -------
    dict
        ``plan_rmse`` (m): RMS of |p_k - plan_k| over k = 1..K (how well it executes its own plan);
        ``path_length`` (m): sum_k |p_k+1 - p_k|; ``ldlj``: the log dimensionless jerk
        -ln((T^3 / v_peak^2) sum_k |d^2 v / dt^2|^2 dt) of the speed profile from finite differences
        (Hogan & Sternad 2009; closer to 0 is smoother; NaN when it never moves); ``arrival_time`` (s):
        the first time after which the robot stays within ``ARRIVAL_TOL`` of its reference's end point,
        for a reference that ends at rest (goals, lines), NaN otherwise or when it never arrives.
    """
    pos = slice(0, min(2, x.shape[1]))
    p = x[:, pos]
    ep = np.linalg.norm(p[1:] - plan[1:, pos], axis=1)
    steps = np.diff(p, axis=0)
    v = steps / dt
    jerk = np.diff(v, 2, axis=0) / dt ** 2
    T = dt * (len(x) - 1)
    v_peak = np.linalg.norm(v, axis=1).max()
    with np.errstate(divide="ignore"):
        ldlj = float(-np.log(T ** 3 / v_peak ** 2 * np.sum(jerk ** 2) * dt)) if v_peak > 0 and len(jerk) else np.nan
    arrival = np.nan
    end = ref[-1, pos]
    # at rest at the end: zero reference velocity (n = 4 references), or a constant reference
    at_rest = np.allclose(ref[-1, 2:4], 0.0) if ref.shape[1] >= 4 else np.allclose(ref[-1], ref[-2])
    if at_rest:
        away = np.flatnonzero(np.linalg.norm(p - end, axis=1) >= ARRIVAL_TOL)
        if len(away) == 0:
            arrival = 0.0
        elif away[-1] < len(p) - 1:
            arrival = float((away[-1] + 1) * dt)
    return {"plan_rmse": float(np.sqrt(np.mean(ep ** 2))), "path_length": float(np.linalg.norm(steps, axis=1).sum()),
            "ldlj": ldlj, "arrival_time": arrival}


def metrics(run: Run, spec: Spec, ref: np.ndarray) -> list[dict]:
    """docs/model.md#7-metrics for every robot of one run.

    e_k = |p_true,k - p_ref,k| over k = 0..K: RMSE = sqrt(mean e^2), max error, IAE = sum e dt;
    total effort = sum_k |u_k| dt, average effort = mean_k |u_k|; the robot's smallest distance to
    any other robot, the time (s) any other robot is closer than r*, the RMSE of the position
    estimate against the truth (and of the velocity estimate, state components 3-4, for n = 4 models;
    NaN otherwise), the controller's wall seconds per control step and, for GBP and the modular
    stack, its solver's iterations per control step (GBP's engine iterations, window k = K included;
    the GTSAM planner's Gauss-Newton iterations; NaN for the LQR stacks); the planning metrics
    of :func:`planning_metrics` (``run.plan`` needed); ``collision_events``: how many times the robot comes
    closer than 2 x robot radius to another (contact events, not steps).
    The position is the first min(2, n) state components.
    """
    dt, R = spec.dt, spec.n_robots
    pos = slice(0, min(2, spec.n))
    e = np.linalg.norm(run.x_true[:, :, pos] - ref[:, :, pos], axis=-1)
    un = np.linalg.norm(run.u, axis=-1)
    est = np.linalg.norm(run.x_est[:, :, pos] - run.x_true[:, :, pos], axis=-1)
    vel_est = np.linalg.norm(run.x_est[:, :, 2:4] - run.x_true[:, :, 2:4], axis=-1) if spec.n == 4 else None
    rows = []
    for i in range(R):
        if R > 1:
            others = [j for j in range(R) if j != i]
            d = np.linalg.norm(run.x_true[others, :, pos] - run.x_true[i, None, :, pos], axis=-1).min(axis=0)
            dmin, below = float(d.min()), float(np.sum(d < spec.weights.safety_radius) * dt)
            contact = d < 2 * spec.weights.robot_radius
            events = int(contact[0]) + int(np.sum(contact[1:] & ~contact[:-1]))
        else:
            dmin, below, events = float("inf"), 0.0, 0
        rows.append({"rmse": float(np.sqrt(np.mean(e[i] ** 2))), "max_error": float(e[i].max()),
                     "iae": float(e[i].sum() * dt), "total_effort": float(un[i].sum() * dt),
                     "avg_effort": float(un[i].mean()), "min_distance": dmin, "time_below_r_star": below,
                     "estimate_rmse": float(np.sqrt(np.mean(est[i] ** 2))),
                     "velocity_estimate_rmse": np.nan if vel_est is None else float(np.sqrt(np.mean(vel_est[i] ** 2))),
                     "seconds_per_step": run.seconds_per_step,
                     "iterations_per_step": run.gbp_iterations / max(run.u.shape[1], 1)
                     if run.controller in ITERATING else np.nan,
                     **planning_metrics(run.x_true[i], run.plan[i], ref[i], dt), "collision_events": events})
    return rows


#: the metrics of the whole team, one row per controller (the per-robot rows repeat them)
TEAM_METRICS = ("min_distance", "time_below_r_star", "seconds_per_step", "iterations_per_step")


def team_rows(per: dict) -> list[dict]:
    """One row per controller from ``{controller: [per-seed list of per-robot metric dicts]}``: the
    closest approach of any two robots (``min_distance``) and the longest time any robot spends
    inside r* (``time_below_r_star``), each as mean and std over the seeds and as the worst seed's
    (``_worst``: the smallest distance, the longest time); wall time and solver iterations per step."""
    out = []
    for c, runs in per.items():
        seeds = {"min_distance": [min(r["min_distance"] for r in robots) for robots in runs],
                 "time_below_r_star": [max(r["time_below_r_star"] for r in robots) for robots in runs],
                 "seconds_per_step": [robots[0]["seconds_per_step"] for robots in runs],
                 "iterations_per_step": [robots[0]["iterations_per_step"] for robots in runs]}
        row = {"controller": c}
        for k, v in seeds.items():
            row[k], row[f"{k}_std"] = float(np.mean(v)), float(np.std(v))
        row["min_distance_worst"] = float(min(seeds["min_distance"]))
        row["time_below_r_star_worst"] = float(max(seeds["time_below_r_star"]))
        out.append(row)
    return out


