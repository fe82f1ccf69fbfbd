"""``unigbp-bench bench``: GBP and GTSAM side by side, in one process, as ratios.

Every time is the median of several runs after a warm-up; solvers compared in a ratio are timed in
turn, round after round (a drifting machine slows both alike). GBP starts from the graph IR (its
"build" is the engine's batched arrays; the IR compile is timed once and reported apart); GTSAM is the
independent reference (:mod:`unigbp_bench.solvers.gtsam_spec`), whose "build" is its own compilation
of the spec into GTSAM factors, so ``ratio`` is GBP's solve over GTSAM's compile + solve. GTSAM on the
IR (``gtsam-ir``, the cross-check) is timed in the same rounds (``gtsam_ir_seconds``, ``ratio_ir``).
Targets are goals reported against, never asserted.
"""

from __future__ import annotations

import cProfile
import dataclasses
import io
import json
import pstats
import time
import tracemalloc
from pathlib import Path

import numpy as np
from tqdm import tqdm

from unigbp_bench import tables
from unigbp_bench.graph import compile_spec, near_pairs, seed_trajectory
from unigbp_bench.io import atomic_savefig, atomic_write_text
from unigbp_bench.solvers.gbp import GBP, solve_gbp
from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
from unigbp_bench.solvers.gtsam_spec import solve_window
from unigbp_bench.spec import load_spec, parse_spec


def solve_gtsam(graph, spec, **kw):
    """The independent GTSAM, built from the spec at every call (no :class:`WindowCache` kept between
    the timed rounds: its build is the whole compilation)."""
    return solve_window(graph, spec=spec, cache=False, **kw)


def _median(fn, repeats: int, warmup: int = 1):
    out = None
    for _ in range(warmup):
        out = fn()
    times = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        out = fn()
        times.append(time.perf_counter() - t0)
    return float(np.median(times)), out


def _gbp(graph, schedule="sweep", tol=1e-8, max_iters=5000, damping=0.0):
    return solve_gbp(graph, schedule=schedule, tol=tol, max_iters=max_iters, damping=damping, covariances=False)


def _flood_iteration(graph, repeats: int, sample_seconds: float = 0.02) -> float:
    """Seconds per flood iteration: the median over ``repeats`` samples, each a run of as many
    iterations as take ``sample_seconds`` (a 0.1 ms iteration timed once is mostly clock noise)."""
    engine = GBP(graph)
    t0 = time.perf_counter()
    engine.iterate_flood()  # warm-up, and a first estimate of the time per iteration
    per = max(time.perf_counter() - t0, 1e-6)
    k = max(1, int(sample_seconds / per))
    samples = []
    for _ in range(repeats):
        t0 = time.perf_counter()
        for _ in range(k):
            engine.iterate_flood()
        samples.append((time.perf_counter() - t0) / k)
    return float(np.median(samples))


def _dev(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def _paired_medians(fns: dict, repeats: int) -> dict:
    """``{name: (median seconds, outputs of the timed runs)}``: one warm-up each, then ``repeats``
    rounds that time every function once in turn, so that a machine whose speed drifts (a shared
    VM) slows all of them alike and the ratios between them stay fair."""
    for fn in fns.values():
        fn()
    times, outs = {name: [] for name in fns}, {name: [] for name in fns}
    for _ in range(repeats):
        for name, fn in fns.items():
            t0 = time.perf_counter()
            outs[name].append(fn())
            times[name].append(time.perf_counter() - t0)
    return {name: (float(np.median(times[name])), outs[name]) for name in fns}


def _compare(graph, spec, schedules: dict, repeats: int, positions_only: bool = False) -> dict:
    """GBP with each schedule against GTSAM on one graph, in one process.

    ``schedules`` maps a schedule name to its keywords (tol, damping, ...). Every time is build + solve
    (median over paired rounds, see ``_paired_medians``); a schedule with ``repeat=False`` (a slow one)
    is timed once, without a warm-up. Ratios against GTSAM's build + optimize (``ratio``) and optimize
    alone (``ratio_optimize``); the best schedule is the fastest that converged to GTSAM's answer (1e-5).
    """
    fns = {"gtsam": lambda: solve_gtsam(graph, spec, covariances=False),
           "gtsam-ir": lambda: solve_gtsam_ir(graph, covariances=False)}
    once = {}
    for name, kw in schedules.items():
        kw = dict(kw)
        (fns if kw.pop("repeat", True) else once)[name] = lambda kw=kw: _gbp(graph, **kw)
    timed = _paired_medians(fns, repeats)
    for name, fn in once.items():
        t0 = time.perf_counter()
        sol = fn()
        timed[name] = (time.perf_counter() - t0, [sol])
    t_gt, refs = timed.pop("gtsam")
    t_ir = timed.pop("gtsam-ir")[0]
    ref, t_opt = refs[-1], float(np.median([r.phases["optimize"] for r in refs]))
    rows = {}
    for name, kw in schedules.items():
        t, sols = timed[name]
        sol = sols[-1]
        a, b = (sol.stack("x")[..., :2], ref.stack("x")[..., :2]) if positions_only else (sol.values, ref.values)
        rows[kw.get("schedule", name)] = {
            "seconds": t, "ratio": t / t_gt, "ratio_optimize": t / t_opt, "ratio_ir": t / t_ir,
            "iterations": sol.iterations,
            "converged": sol.converged, "residual": sol.residual, "max_abs_deviation": _dev(a, b),
            "phases": sol.phases}
    ok = {k: v for k, v in rows.items() if v["converged"] and v["max_abs_deviation"] < 1e-5}
    best = min(ok, key=lambda k: ok[k]["seconds"]) if ok else min(rows, key=lambda k: rows[k]["seconds"])
    b = rows[best]
    return {"factors": graph.n_factors, "variables": graph.n_variables, "gbp_seconds": b["seconds"],
            "gtsam_seconds": t_gt, "gtsam_optimize_seconds": t_opt, "gtsam_ir_seconds": t_ir, "ratio": b["ratio"],
            "ratio_ir": b["ratio_ir"],
            "ratio_optimize": b["ratio_optimize"], "iterations": b["iterations"],
            "max_abs_deviation": b["max_abs_deviation"], "best_schedule": best, "schedules": rows,
            "gtsam_phases": ref.phases}


def _schedules(tol: float, flood: bool = True, flood_damping: float = 0.0) -> dict:
    out = {"sweep": {"schedule": "sweep", "tol": tol}, "cluster": {"schedule": "cluster", "tol": tol}}
    if flood:
        out["flood"] = {"schedule": "flood", "tol": tol, "damping": flood_damping, "repeat": False}
    return out


def linear_case(repeats: int) -> dict:
    spec = load_spec("exp1")  # 2 robots, dt = 0.1, N = 200, tracking
    t_ir, g = _median(lambda: compile_spec(spec), repeats)
    flood = _flood_iteration(g, 5 * repeats)
    return {"id": "linear-200", **_compare(g, spec, _schedules(1e-8), repeats), "ir_compile_seconds": t_ir,
            "flood_seconds_per_iteration": flood, "flood_us_per_factor_iteration": 1e6 * flood / g.n_factors,
            "targets": "ratio <= 0.25 (best schedule, build + optimize); flood <= 1 us per factor-iteration"}


def paper_case(repeats: int) -> dict:
    spec = dataclasses.replace(load_spec("exp1"), dt=0.01, horizon=2000)  # the public code's size
    g = compile_spec(spec)
    flood = _flood_iteration(g, repeats)
    # flooding a 2000-step chain to convergence takes more than 2000 iterations: its time per iteration only
    return {"id": "paper-2000", **_compare(g, spec, _schedules(1e-6, flood=False), repeats),
            "flood_seconds_per_iteration": flood, "flood_us_per_factor_iteration": 1e6 * flood / g.n_factors,
            "speedup_vs_public_code_iteration": 5.5 / flood,
            "targets": "ratio <= 0.15 (best schedule); one flood iteration <= 10 ms (public code: 5.5 s)"}


def collision_case(repeats: int) -> dict:
    spec = load_spec("exp3")  # crossing lines, collision factors, N = 200
    g = compile_spec(spec)
    case = _compare(g, spec, _schedules(1e-9, flood_damping=0.5), max(1, repeats // 2), positions_only=True)
    return {"id": "collision-200", **case, "min_distance_gtsam": solve_gtsam(g, spec, covariances=False).min_distance(),
            "targets": "ratio <= 0.5 (best schedule), positions to 1e-5"}


def stiff_case(repeats: int) -> dict:
    """exp1 with sigma_dynamics = 1e-6 (precision 1e12 next to unit weights)."""
    spec = load_spec("exp1")
    spec = dataclasses.replace(spec, weights=dataclasses.replace(spec.weights, sigma_dynamics=1e-6))
    g = compile_spec(spec)
    case = _compare(g, spec, _schedules(1e-8, flood=False), repeats)
    gt = solve_gtsam(g, spec, covariances=False)
    u_gbp = _gbp(g, schedule=case["best_schedule"]).stack("u")
    return {"id": "stiff-exp1", **case, "u_max_abs_deviation": _dev(u_gbp, gt.stack("u")),
            "targets": "both solve it; inputs agree"}


def closed_loop_case() -> dict:
    from unigbp_bench.control import LoopSettings, run_controller

    spec = load_spec("exp1")
    t0 = time.perf_counter()
    run = run_controller(spec, "gbp", LoopSettings(policy="receding", window=50), seed=0)
    wall = time.perf_counter() - t0
    g = compile_spec(spec, horizon=50)
    return {"id": "closed-loop-exp1", "factors": g.n_factors, "variables": g.n_variables, "gbp_seconds": wall,
            "gtsam_seconds": None, "ratio": None, "iterations": run.gbp_iterations, "max_abs_deviation": None,
            "best_schedule": spec.solver.schedule,
            "seconds_per_control_step": run.seconds_per_step,
            "targets": "whole 20 s run (200 steps, receding N = 50, converged each step) <= 5 s"}


#: Control steps of the closed-loop planning cases: through the closest approach of the robots (exp2 near
#: step 110, exp3 near step 40), where the planners' windows have active collision hinges.
CLOSED_LOOP_STEPS = {"exp2": 120, "exp3": 70}


def closed_loop_planning_case(name: str, steps: int | None = None) -> dict:
    """GBP and the modular stack (GTSAM planner -> KF -> LQR) in closed loop on study ``name`` (its
    settings: receding window N = 50, converged each step), the first ``steps`` control steps, one after
    the other in this process: wall seconds and Gauss-Newton iterations per control step of each (the
    modular stack's iterations are its planner's; ``Run.gbp_iterations``)."""
    from unigbp_bench.control import MODULAR, run_controller
    from unigbp_bench.studies.experiments import STUDIES

    cfg = STUDIES[name]
    base = load_spec(cfg["spec"])
    steps = CLOSED_LOOP_STEPS[name] if steps is None else int(steps)
    spec = dataclasses.replace(base, duration=steps * base.dt)
    out = {}
    for controller in ("gbp", MODULAR):
        run_controller(dataclasses.replace(base, duration=2 * base.dt), controller, cfg["settings"], seed=0)  # warm-up
        t0 = time.perf_counter()
        run = run_controller(spec, controller, cfg["settings"], seed=0)
        out[controller] = (time.perf_counter() - t0, run)
    g = compile_spec(spec, horizon=cfg["settings"].window)
    (wall_g, gbp), (wall_m, mod) = out["gbp"], out[MODULAR]
    return {"id": f"closed-loop-{name}", "factors": g.n_factors, "variables": g.n_variables,
            "gbp_seconds": gbp.seconds_per_step, "gtsam_seconds": None, "ratio": None,
            "iterations": gbp.gbp_iterations / steps, "max_abs_deviation": None,
            "best_schedule": cfg["settings"].schedule, "steps": steps,
            "gbp_seconds_per_step": gbp.seconds_per_step, "modular_seconds_per_step": mod.seconds_per_step,
            "gbp_iterations_per_step": gbp.gbp_iterations / steps,
            "modular_iterations_per_step": mod.gbp_iterations / steps,
            "gbp_wall_seconds": wall_g, "modular_wall_seconds": wall_m,
            "targets": "per control step: GBP <= 2 Gauss-Newton iterations on average; both well inside 0.1 s"}


def team_window(robots: int = 64, fraction: float = 0.25):
    """The team study's distributed window of the ``robots``-robot circle swap after ``fraction`` of the
    travel time: every robot on its reference line at that time (a ``1 - 2 fraction`` of the circle's
    radius from the centre), at the reference's velocity, the collision factors between the robots
    within the study's comms radius.
    Returns (spec, graph, positions (R, 2))."""
    from unigbp_bench.control import LoopSettings
    from unigbp_bench.control.gbp_distributed import neighbour_window
    from unigbp_bench.studies import team
    from unigbp_bench.studies.scenarios import scenario_spec

    spec = scenario_spec("circle-swap", robots)
    travel = spec.robots[0].reference.duration
    t0 = round(fraction * travel / spec.dt) * spec.dt
    starts = np.array([[*r.reference(t0)[0, :2], *r.reference(t0)[0, 2:4]] for r in spec.robots])
    _, s = team.loop_settings("distributed", spec)
    pairs = neighbour_window(spec, LoopSettings(window=s.window, comms=s.comms), starts[:, :2])
    return spec, compile_spec(spec, t0=t0, starts=starts, horizon=s.window, collision_pairs=pairs), starts[:, :2]


def team_case(repeats: int, robots: int = 64) -> dict:
    """One control step of the team study's distributed GBP (its engine built on the window and
    ``team.ITERS`` outer steps of ``team.EXCHANGES`` exchanges each, as each step of the controller) against
    GTSAM's exact MAP of the same window (compile + Gauss-Newton to convergence), timed in the same rounds
    (:func:`team_window`)."""
    from unigbp_bench.solvers.distributed import DistributedGBP
    from unigbp_bench.studies import team

    spec, g, pos = team_window(robots)
    _, s = team.loop_settings("distributed", spec)

    def gbp():
        engine = DistributedGBP(g, s.gbp_settings(spec), comms=s.comms, positions=pos)
        return engine.solve(max_iters=s.iters, tol=0.0, covariances=False, raise_on_divergence=False)

    timed = _paired_medians({"gbp": gbp, "gtsam": lambda: solve_gtsam(g, spec, covariances=False)}, repeats)
    (t_gbp, sols), (t_gt, refs) = timed["gbp"], timed["gtsam"]
    hinges = sum(len(b) for b in g.batches if b.name == "collision")
    return {"id": f"team-{robots}", "factors": g.n_factors, "variables": g.n_variables, "gbp_seconds": t_gbp,
            "gtsam_seconds": t_gt, "ratio": t_gbp / t_gt, "iterations": s.iters,
            "max_abs_deviation": _dev(sols[-1].values, refs[-1].values), "best_schedule": "robots (distributed)",
            "collision_factors": hinges, "gtsam_iterations": refs[-1].iterations,
            "gbp_min_distance": api_min_distance(sols[-1]), "gtsam_min_distance": api_min_distance(refs[-1]),
            "targets": f"one control step, GBP ({s.iters} outer steps, {s.comms.external_iters} exchanges each) / "
                       "GTSAM (exact MAP) <= 0.1"}


def api_min_distance(sol) -> float:
    """The closest approach (m) of any two robots' planned positions over the window."""
    x = sol.stack("x")[:, :, :2]
    i, j = np.triu_indices(x.shape[0], 1)
    return float(np.linalg.norm(x[i] - x[j], axis=-1).min())


def scale_spec(R: int, seed: int = 0, N: int = 50):
    """R robots, random starts and goals in a square whose area grows with R (constant density)."""
    rng = np.random.default_rng(seed)
    side = 3.0 * np.sqrt(R)
    robots = [{"start": [*map(float, rng.uniform(0, side, 2)), 0.0, 0.0],
               "goal": [float(v) for v in rng.uniform(0, side, 2)]} for _ in range(R)]
    return parse_spec({"name": f"scale-{R}", "mode": "planning", "collisions": True,
                       "time": {"dt": 0.1, "horizon": N}, "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1]},
                       "robots": robots}, f"scale-{R}")


def scale_case(robot_counts, repeats: int) -> dict:
    """Seconds per flood iteration as the team grows; collision factors from a spatial query."""
    rows = []
    for R in robot_counts:
        spec = scale_spec(R)
        radius = spec.weights.safety_radius * 1.5  # pairs that can come within r*, with a margin
        pos = np.array([seed_trajectory(spec, i) for i in range(R)])[:, :, :2]
        engine = None
        for _round in range(3):  # re-query the pairs as the estimates move, warm-starting GBP
            pairs = near_pairs(pos, radius)
            g = compile_spec(spec, collision_pairs=pairs)
            new = GBP(g)
            if engine is not None:
                new.warm_start(engine, shift=0)
            engine = new
            engine.solve(schedule="flood", max_iters=20, tol=1e-9, covariances=False, raise_on_divergence=False)
            X = [g.id(i, "x", k) for i in range(R) for k in range(spec.horizon + 1)]
            pos = engine.means[X, :2].reshape(R, -1, 2)
        per_iter = _flood_iteration(g, repeats)
        tracemalloc.start()
        e = GBP(g)
        e.iterate_flood()
        _, peak = tracemalloc.get_traced_memory()
        tracemalloc.stop()
        rows.append({"robots": R, "factors": g.n_factors, "collision_factors": int(len(pairs)),
                     "all_pairs_would_be": R * (R - 1) // 2 * spec.horizon, "seconds_per_iteration": per_iter,
                     "peak_memory_mb": peak / 2 ** 20})
    t = np.log([r["seconds_per_iteration"] for r in rows])
    slope = float(np.polyfit(np.log([r["robots"] for r in rows]), t, 1)[0])
    slope_factors = float(np.polyfit(np.log([r["factors"] for r in rows]), t, 1)[0])
    last = rows[-1]
    return {"id": "scale", "factors": last["factors"], "variables": None, "gbp_seconds": last["seconds_per_iteration"],
            "gtsam_seconds": None, "ratio": None, "iterations": None, "max_abs_deviation": None,
            "best_schedule": "flood",
            "loglog_slope": slope, "loglog_slope_vs_factors": slope_factors, "rows": rows,
            "targets": "slope <= 1.15; 128 robots <= 50 ms per iteration"}


def size_sweep(sizes, repeats: int) -> list[dict]:
    """GBP (sweep to 1e-8, and one flood iteration) and GTSAM times against graph size (exp1, N varied)."""
    out = []
    for N in sizes:
        spec = dataclasses.replace(load_spec("exp1"), horizon=N)
        g = compile_spec(spec)
        timed = _paired_medians({"gbp": lambda g=g: _gbp(g),
                                 "gtsam": lambda g=g, spec=spec: solve_gtsam(g, spec, covariances=False),
                                 "gtsam-ir": lambda g=g: solve_gtsam_ir(g, covariances=False)}, repeats)
        t_gbp, t_gt = timed["gbp"][0], timed["gtsam"][0]
        out.append({"N": N, "factors": g.n_factors, "gbp_sweep_seconds": t_gbp, "gtsam_seconds": t_gt,
                    "gtsam_ir_seconds": timed["gtsam-ir"][0],
                    "gbp_flood_iteration_seconds": _flood_iteration(g, repeats)})
    return out


def profile_flood(horizon: int = 2000) -> list[dict]:
    """Where one flood iteration spends its time (cProfile, paper-2000 graph)."""
    g = compile_spec(dataclasses.replace(load_spec("exp1"), dt=0.01, horizon=horizon))
    engine = GBP(g)
    prof = cProfile.Profile()
    prof.enable()
    for _ in range(5):
        engine.iterate_flood()
    prof.disable()
    st = pstats.Stats(prof, stream=io.StringIO())
    total = sum(v[2] for v in st.stats.values())
    rows = sorted(((v[2], f"{Path(k[0]).name}:{k[2]}") for k, v in st.stats.items()), reverse=True)[:6]
    return [{"function": name, "share": t / total} for t, name in rows]


def _figure(sweep: list[dict], path: Path):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    f = [r["factors"] for r in sweep]
    fig, ax = plt.subplots(figsize=(6, 4))
    ax.loglog(f, [r["gbp_sweep_seconds"] for r in sweep], "o-", label="GBP sweep to 1e-8 (build + solve)")
    ax.loglog(f, [r["gbp_flood_iteration_seconds"] for r in sweep], "s--", label="GBP one flood iteration")
    ax.loglog(f, [r["gtsam_seconds"] for r in sweep], "^-", label="GTSAM build + solve (independent compile)")
    ax.loglog(f, [r["gtsam_ir_seconds"] for r in sweep], "v:", label="GTSAM on the IR (gtsam-ir)")
    ax.set(xlabel="factors (2 robots, tracking, N varied)", ylabel="seconds", title="time vs graph size")
    ax.legend(fontsize=8)
    atomic_savefig(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_bench(out: Path, quick: bool = False) -> int:
    repeats = 2 if quick else 5
    steps = [("linear-200", lambda: linear_case(repeats)), ("paper-2000", lambda: paper_case(repeats)),
             ("collision-200", lambda: collision_case(repeats)), ("stiff-exp1", lambda: stiff_case(repeats)),
             ("closed-loop-exp1", closed_loop_case),
             ("closed-loop-exp2", lambda: closed_loop_planning_case("exp2")),
             ("closed-loop-exp3", lambda: closed_loop_planning_case("exp3")),
             ("scale", lambda: scale_case((2, 8, 32) if quick else (2, 8, 32, 128), repeats)),
             ("team-64", lambda: team_case(1))]  # GTSAM on thousands of hinges: one round after the warm-up
    if quick:
        steps = [s for s in steps if s[0] in ("linear-200", "scale")]
    cases = []
    for _name, fn in tqdm(steps, desc="bench", unit="case"):
        cases.append(fn())
    sweep = size_sweep((50, 200, 800) if quick else (50, 100, 200, 400, 800, 1600), repeats)
    doc = {"cases": cases, "size_sweep": sweep, "profile_flood_paper_2000": profile_flood(500 if quick else 2000),
           "quick": quick}
    out = Path(out)
    atomic_write_text(out / "bench.json", json.dumps(doc, indent=2))
    _figure(sweep, out / "bench.png")
    rows = []
    for c in cases:
        for sched, r in (c.get("schedules") or {c["best_schedule"]: None}).items():
            r = r or {"seconds": c["gbp_seconds"], "ratio": c["ratio"], "iterations": c["iterations"],
                      "max_abs_deviation": c["max_abs_deviation"], "converged": None}
            rows.append({"case": c["id"], "schedule": sched + (" (best)" if sched == c["best_schedule"] and
                                                              c.get("schedules") else ""),
                         "factors": c["factors"], "gbp s": r["seconds"],
                         "gtsam s (build + optimize)": "-" if c["gtsam_seconds"] is None else c["gtsam_seconds"],
                         "ratio": "-" if r["ratio"] is None else r["ratio"],
                         "gtsam optimize s": c.get("gtsam_optimize_seconds") or "-",
                         "ratio to optimize": r.get("ratio_optimize") or "-",
                         "ratio to gtsam-ir": r.get("ratio_ir") or "-",
                         "iterations": "-" if r["iterations"] is None else r["iterations"],
                         "converged": "-" if r["converged"] is None else ("yes" if r["converged"] else "NO"),
                         "max abs dev": "-" if r["max_abs_deviation"] is None else r["max_abs_deviation"]})
    md = ["# unigbp-bench bench", "", tables.markdown(rows, digits=3), ""]
    for c in cases:
        extra = {k: v for k, v in c.items() if k not in ("id", "rows", "schedules", "phases", "gtsam_phases")
                 and not isinstance(v, dict) and k not in ("factors", "variables", "gbp_seconds", "gtsam_seconds",
                                                           "ratio", "iterations", "max_abs_deviation")}
        md.append(f"- `{c['id']}`: " + ", ".join(f"{k} = {v:.3g}" if isinstance(v, float) else f"{k} = {v}"
                                                  for k, v in extra.items() if v is not None))
        if "rows" in c:
            md += ["", tables.markdown(c["rows"], digits=3)]
    phases = [{"case": c["id"], "schedule": k, **{f"gbp {p} s": v for p, v in r["phases"].items()},
               **{f"gtsam {p} s": v for p, v in c["gtsam_phases"].items()}}
              for c in cases if c.get("schedules") for k, r in c["schedules"].items()]
    md += ["", "Per phase (seconds; GBP build = the engine's set-up from the IR, GTSAM build = its own compilation "
           "of the spec):", "",
           tables.markdown(phases, digits=3)]
    md += ["", "Where a flood iteration spends its time:", "",
           tables.markdown(doc["profile_flood_paper_2000"], digits=2), "", "![time vs graph size](bench.png)"]
    atomic_write_text(out / "bench.md", "\n".join(md) + "\n")
    print(tables.markdown(rows, digits=3))
    print(f"wrote {out / 'bench.json'} and bench.md, bench.png")
    return 0
