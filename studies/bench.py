"""``unigbp-bench bench``: GBP and GTSAM side by side, in one process, as ratios.

Every time is the median of several runs after a warm-up. GBP and GTSAM both start from the same
graph IR: "build" is the solver's own set-up (the GBP engine's batched arrays; GTSAM's factors), the
IR compile is timed once and reported apart. Targets are goals reported against, never asserted.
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
from unigbp_bench.solvers.gbp import GBP
from unigbp_bench.solvers.gtsam_backend import solve_gtsam
from unigbp_bench.spec import load_spec, parse_spec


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


def _gbp(graph, schedule="sweep", tol=1e-8, max_iters=5000):
    return GBP(graph).solve(schedule=schedule, tol=tol, max_iters=max_iters, covariances=False)


def _flood_iteration(graph, repeats: int) -> float:
    engine = GBP(graph)
    engine.iterate_flood()

    def one():
        engine.iterate_flood()
        engine.belief_means()

    return _median(one, repeats, warmup=1)[0]


def _dev(a, b) -> float:
    return float(np.max(np.abs(np.asarray(a) - np.asarray(b))))


def _case(cid, graph, gbp_s, gtsam_s, iters, dev, **extra) -> dict:
    return {"id": cid, "factors": graph.n_factors, "variables": graph.n_variables, "gbp_seconds": gbp_s,
            "gtsam_seconds": gtsam_s, "ratio": None if gtsam_s is None else gbp_s / gtsam_s,
            "iterations": iters, "max_abs_deviation": dev, **extra}


def linear_case(repeats: int) -> dict:
    spec = load_spec("exp1")  # 2 robots, dt = 0.1, N = 200, tracking
    t_ir, g = _median(lambda: compile_spec(spec), repeats)
    t_gbp, sol = _median(lambda: _gbp(g), repeats)
    t_gt, ref = _median(lambda: solve_gtsam(g, covariances=False), repeats)
    flood = _flood_iteration(g, 5 * repeats)
    return _case("linear-200", g, t_gbp, t_gt, sol.iterations, _dev(sol.values, ref.values),
                 ir_compile_seconds=t_ir, flood_seconds_per_iteration=flood,
                 flood_us_per_factor_iteration=1e6 * flood / g.n_factors,
                 targets="ratio <= 1.0; flood <= 1 us per factor-iteration")


def paper_case(repeats: int) -> dict:
    spec = dataclasses.replace(load_spec("exp1"), dt=0.01, horizon=2000)  # the public code's size
    g = compile_spec(spec)
    flood = _flood_iteration(g, repeats)
    t_gbp, sol = _median(lambda: _gbp(g, tol=1e-6), max(1, repeats // 2), warmup=0)
    t_gt, ref = _median(lambda: solve_gtsam(g, covariances=False), repeats)
    return _case("paper-2000", g, t_gbp, t_gt, sol.iterations, _dev(sol.values, ref.values),
                 flood_seconds_per_iteration=flood, flood_us_per_factor_iteration=1e6 * flood / g.n_factors,
                 speedup_vs_public_code_iteration=5.5 / flood,
                 targets="one flood iteration <= 10 ms (public code: 5.5 s); sweep time to 1e-6 reported")


def collision_case(repeats: int) -> dict:
    g = compile_spec(load_spec("exp3"))  # crossing lines, collision factors, N = 200
    t_gbp, sol = _median(lambda: _gbp(g, tol=1e-9), max(1, repeats // 2), warmup=0)
    t_gt, ref = _median(lambda: solve_gtsam(g, covariances=False), repeats)
    dev = _dev(sol.stack("x")[..., :2], ref.stack("x")[..., :2])
    return _case("collision-200", g, t_gbp, t_gt, sol.iterations, dev, gbp_converged=sol.converged,
                 min_distance_gbp=sol.min_distance(), min_distance_gtsam=ref.min_distance(),
                 targets="ratio <= 1.0, positions to 1e-5")


def closed_loop_case() -> dict:
    from unigbp_bench.studies.closed_loop import LoopSettings, run_controller

    spec = load_spec("exp1")
    t0 = time.perf_counter()
    run = run_controller(spec, "gbp", LoopSettings(policy="receding", window=50), seed=0)
    wall = time.perf_counter() - t0
    g = compile_spec(spec, horizon=50)
    return {"id": "closed-loop-exp1", "factors": g.n_factors, "variables": g.n_variables, "gbp_seconds": wall,
            "gtsam_seconds": None, "ratio": None, "iterations": run.gbp_iterations, "max_abs_deviation": None,
            "seconds_per_control_step": run.seconds_per_step,
            "targets": "whole 20 s run (200 steps, receding N = 50, converged each step) <= 5 s"}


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
    slope = float(np.polyfit(np.log([r["robots"] for r in rows]), np.log([r["seconds_per_iteration"]
                                                                            for r in rows]), 1)[0])
    last = rows[-1]
    return {"id": "scale", "factors": last["factors"], "variables": None, "gbp_seconds": last["seconds_per_iteration"],
            "gtsam_seconds": None, "ratio": None, "iterations": None, "max_abs_deviation": None,
            "loglog_slope": slope, "rows": rows,
            "targets": "slope <= 1.15; 128 robots <= 50 ms per iteration"}


def size_sweep(sizes, repeats: int) -> list[dict]:
    """GBP (sweep to 1e-8, and one flood iteration) and GTSAM times against graph size (exp1, N varied)."""
    out = []
    for N in sizes:
        g = compile_spec(dataclasses.replace(load_spec("exp1"), horizon=N))
        t_gbp, _ = _median(lambda g=g: _gbp(g), repeats)
        t_gt, _ = _median(lambda g=g: solve_gtsam(g, covariances=False), repeats)
        out.append({"N": N, "factors": g.n_factors, "gbp_sweep_seconds": t_gbp, "gtsam_seconds": t_gt,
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
        engine.belief_means()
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
    ax.loglog(f, [r["gtsam_seconds"] for r in sweep], "^-", label="GTSAM build + solve")
    ax.set(xlabel="factors (2 robots, tracking, N varied)", ylabel="seconds", title="time vs graph size")
    ax.legend(fontsize=8)
    atomic_savefig(fig, path, dpi=110, bbox_inches="tight")
    plt.close(fig)


def run_bench(out: Path, quick: bool = False) -> int:
    repeats = 2 if quick else 5
    steps = [("linear-200", lambda: linear_case(repeats)), ("paper-2000", lambda: paper_case(repeats)),
             ("collision-200", lambda: collision_case(repeats)), ("closed-loop-exp1", closed_loop_case),
             ("scale", lambda: scale_case((2, 8, 32) if quick else (2, 8, 32, 128), repeats))]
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
    rows = [{"case": c["id"], "factors": c["factors"], "gbp s": c["gbp_seconds"],
             "gtsam s": "-" if c["gtsam_seconds"] is None else c["gtsam_seconds"],
             "ratio": "-" if c["ratio"] is None else c["ratio"],
             "iterations": "-" if c["iterations"] is None else c["iterations"],
             "max abs dev": "-" if c["max_abs_deviation"] is None else c["max_abs_deviation"]} for c in cases]
    md = ["# unigbp-bench bench", "", tables.markdown(rows, digits=3), ""]
    for c in cases:
        extra = {k: v for k, v in c.items() if k not in ("id", "rows") and k not in rows[0]}
        md.append(f"- `{c['id']}`: " + ", ".join(f"{k} = {v:.3g}" if isinstance(v, float) else f"{k} = {v}"
                                                  for k, v in extra.items() if v is not None))
        if "rows" in c:
            md += ["", tables.markdown(c["rows"], digits=3)]
    md += ["", "Where a flood iteration spends its time:", "",
           tables.markdown(doc["profile_flood_paper_2000"], digits=2), "", "![time vs graph size](bench.png)"]
    atomic_write_text(out / "bench.md", "\n".join(md) + "\n")
    print(tables.markdown(rows, digits=3))
    print(f"wrote {out / 'bench.json'} and bench.md, bench.png")
    return 0
