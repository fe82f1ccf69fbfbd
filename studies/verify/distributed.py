"""T5, distributed GBP: on an ideal network the distributed fixed point is the centralised one and
GTSAM's; no message crosses the communication radius; the bytes per robot per step stay flat as the
team grows at fixed density; and what message failures cost in closed loop.
"""

from __future__ import annotations

import dataclasses

import numpy as np

from unigbp_bench.graph import compile_spec
from unigbp_bench.randspec import random_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.studies.verify.claims import Cases, Claim, deviation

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
        row = {"distributed_vs_central": deviation(dist.values, central.values),
               "distributed_vs_gtsam": deviation(dist.values, ref.values), "iterations": dist.iterations,
               "converged": dist.converged, "external_messages": rep["total_messages_external"]}
        equal[f"{name}/central"] = row["distributed_vs_central"]
        if name.startswith("random"):
            # the hinge is non-convex: GTSAM may stop in another local minimum; the reference is the
            # graph with the hinges linearised at GTSAM's solution (one MAP)
            frozen = g.linearised(ref.values)
            fd, _ = solve_distributed(frozen, **tight)
            row["frozen_distributed_vs_gtsam"] = deviation(fd.values, solve_gtsam_ir(frozen, covariances=False).values)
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
