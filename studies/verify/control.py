"""T2 and T3, control: without measurements the MAP inputs are the finite-horizon tracking LQR's (soft
and hard dynamics) and the first gain tends to dlqr's (T2); the paper's own eq. (25) graph, built on
the IR, is the LQR with corrected weights, not with the paper's literal ones (T3).
"""

from __future__ import annotations

import numpy as np

from unigbp_bench import factors as fac
from unigbp_bench.baselines.lqr import dlqr_gain, finite_horizon_lqr, spec_lqr
from unigbp_bench.graph import Graph, Layout, compile_spec
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.spec import Spec
from unigbp_bench.studies.verify.claims import TOL, Cases, Claim, deviation, with_weights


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
            spec = with_weights(spec0, sigma_dynamics=sd)
            g = compile_spec(spec)
            u_lqr = _lqr_inputs(spec, lambda i, s=spec: spec_lqr(s, i, soft=True))
            soft["gbp"][f"{name}/sigma_dyn={sd:g}"] = deviation(solve_gbp(g, covariances=False).stack("u"), u_lqr)
            u_gtsam = solve_gtsam(g, spec=spec, covariances=False).stack("u")
            soft["gtsam"][f"{name}/sigma_dyn={sd:g}"] = deviation(u_gtsam, u_lqr)
    hard = {"gtsam": {}, "gbp_sigma_dynamics_1e-5": {}}
    for name, spec in cases.tracking().items():
        u_lqr = _lqr_inputs(spec, lambda i, s=spec: spec_lqr(s, i, soft=False))
        u_hard = solve_gtsam(compile_spec(spec), spec=spec, hard_dynamics=True, covariances=False).stack("u")
        hard["gtsam"][name] = deviation(u_hard, u_lqr)
        near = compile_spec(with_weights(spec, sigma_dynamics=1e-5))
        hard["gbp_sigma_dynamics_1e-5"][name] = deviation(solve_gbp(near, covariances=False).stack("u"), u_lqr)
    spec = cases.shipped["exp1"]
    K_inf = dlqr_gain(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R)
    series = {}
    for N in (5, 10, 20, 50, 100, 200, 400):
        lqr = finite_horizon_lqr(spec.A_d, spec.B_d, spec.weights.Q, spec.weights.R, spec.weights.S,
                                 np.zeros((N + 1, spec.n)))
        series[N] = deviation(lqr.K[0], K_inf)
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
            corrected[solver][name] = deviation(sol.stack("u"), u_fixed)
        literal[name] = deviation(sols["gtsam"].stack("u"), u_paper)
    return [
        Claim("T3-corrected", "The MAP of the paper's eq. (25) graph equals LQR with tracking weight Q/2 "
              "for k < N and (Q^-1 + S^-1)^-1 at k = N", "must-hold",
              max(max(v.values()) for v in corrected.values()), TOL, len(corrected["gbp"]), corrected),
        Claim("T3-paper-literal", "The MAP of the paper's eq. (25) graph equals LQR with Q and S (the paper's "
              "eq. 28)", "must-fail", max(literal.values()), TOL, len(literal),
              {"max_abs_input_gap_per_case": literal, "paper_geometry_gap": literal["exp1"]}),
    ]
