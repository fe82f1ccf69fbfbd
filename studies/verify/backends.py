"""T0, backend agreement: GBP on the IR of :func:`~unigbp_bench.graph.compile_spec` against GTSAM on the
independent compilation of the same spec (:mod:`unigbp_bench.solvers.gtsam_spec`), means and covariances
on trees, means on the loopy graphs with the collision hinges frozen at GTSAM's solution; estimation and
joint windows with sensor nodes too.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.graph import compile_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.spec import Spec
from unigbp_bench.studies.verify.claims import (
    TOL,
    Cases,
    Claim,
    deviation,
    position_sensor,
    simulate_measurements,
)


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
    out = {"means": deviation(sol.values, ref.values), "gbp": sol, "gtsam": ref}
    if covariances:
        out["covariances"] = max(deviation(a, b) for a, b in zip(sol.cov, ref.cov, strict=True))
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
            mean_dev[key] = deviation(sol.values, ref.values)
            cov_dev[key] = max(deviation(a, b) for a, b in zip(sol.cov, ref.cov, strict=True))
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
        loopy_dev[name] = deviation(sol.values, ref.values)
        mean_dev[f"{name}-frozen-hinge/sweep"] = loopy_dev[name]
        mean_dev[f"{name}-frozen-hinge/sweep-vs-independent-map"] = deviation(sol.values, sol_nl.values)
        xs = [v for v in range(g.n_variables) if g.kind[v] == "x"]
        ratios = np.array([np.diag(sol.cov[v])[:2] / np.diag(ref.cov[v])[:2] for v in xs])
        loopy_cov_dev[name] = max(deviation(sol.cov[v], ref.cov[v]) for v in xs)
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
