"""``unigbp-bench study comms``: distributed GBP in closed loop as the network degrades.

The scenario, in gbpplanner's style (Patwardhan et al. 2023): R robots evenly spaced on a circle, each
swapping to the antipodal point along a straight-line reference (planning mode, collision hinges), so
that all of them meet in the middle. The circle's radius keeps the spacing along it fixed
(``SPACING`` m between neighbours, at least ``MIN_CIRCLE`` m): the density of the team does not change
with its size. The GBP controller runs distributed (:class:`~unigbp_bench.solvers.distributed.DistributedGBP`,
receding window, ``ITERS`` outer steps per half control step); collision factors exist only between robots
within the communication radius of each other at that step.

Three sweeps over seeds (each seed draws the sensor noise and the network's faults):

* ``gamma``: the failure rate in (0, 0.1, 0.3, 0.5, 0.7) at R = 8 and the default radius;
* ``radius``: the communication radius at R = 8, gamma = 0;
* ``team``: R in (4, 8, 16, 32) (``--max-robots`` doubles further) at gamma = 0.

Metrics per run (true plant states, K control steps of dt): ``min_distance`` (m) between any two robots;
``time_inside_r_star`` (s) during which some pair is closer than r*; ``collisions``: robot pairs that were
ever closer than 2 x robot radius; ``makespan`` (s): the first time every robot is within ``GOAL_TOL`` m
of its goal (NaN: not within the run); ``path_length`` (m, mean per robot); ``log_dimensionless_jerk``
(mean per robot, -ln(T^3 / v_peak^2 * integral |d^2 v / dt^2|^2 dt), higher is smoother);
``bytes_external_per_robot_step``: external bytes sent per robot per control step (canonical form, see
:mod:`unigbp_bench.solvers.distributed`). And on the first window, the error of the distributed
solution against GTSAM on the same graph (max abs over the window's values) over outer steps and over
external messages sent (``window_error``; the figure ``comms_error.png``).

Outputs in ``DIR/comms/``: ``comms.csv`` (one row per run), ``comms.md`` (means over seeds),
``comms_vs_gamma.png``, ``comms_vs_radius.png``, ``comms_vs_team.png``, ``comms_error.png``.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
from tqdm import tqdm

from unigbp_bench import tables
from unigbp_bench.control import LoopSettings, run_controller
from unigbp_bench.graph import compile_spec
from unigbp_bench.io import atomic_savefig, atomic_write_text
from unigbp_bench.settings import CommsSettings
from unigbp_bench.solvers.distributed import DistributedGBP, neighbour_pairs
from unigbp_bench.spec import Spec, load_spec, parse_spec

SPACING = 2.0  # m between neighbours along the circle
MIN_CIRCLE = 3.0  # m: the smallest circle (small teams)
SPEED = 2.0  # m/s along the reference
DT = 0.2  # s
WINDOW = 10  # steps of the receding window
ITERS = 10  # outer steps (GBP iterations) per half control step
RADIUS = 5.0  # m: the default communication radius
GOAL_TOL = 0.5  # m: "at the goal" for the makespan
SETTLE = 4.0  # s the run goes on after the references end
GAMMAS = (0.0, 0.1, 0.3, 0.5, 0.7)
RADII = (2.5, 5.0, 10.0, math.inf)
SIZES = (4, 8, 16, 32)
BASE_ROBOTS = 8
ERROR_ITERS = 150  # outer steps of the first-window error curves


def circle_doc(robots: int, rho: float, speed: float, dt: float = DT, window: int = WINDOW,
               start_speed: float = 0.0, robot_radius: float | None = None, name: str | None = None) -> dict:
    """R robots on a circle swapping to the antipodal points, as a spec document (planning mode, collisions on).

    Robot i starts at rho (cos a_i, sin a_i) (m), a_i = 2 pi i / R, moving towards the centre at
    ``start_speed`` (m/s); its reference is the line to the antipodal point over 2 rho / ``speed`` seconds;
    the run lasts that long plus ``SETTLE`` s. ``robot_radius`` (m), when given, sets
    ``weights.robot_radius`` and the hinge's r* = 2.2 x robot radius (gbpplanner's d_s); else the defaults.
    """
    travel = 2 * rho / speed
    doc = {"name": name or f"circle-{robots}", "mode": "planning", "collisions": True,
           "time": {"dt": dt, "horizon": window, "duration": round(travel + SETTLE, 9)},
           "weights": {"Q": [10.0, 10.0, 1.0, 1.0], "R": [1.0, 1.0]}, "robots": []}
    if robot_radius is not None:
        doc["weights"].update(robot_radius=robot_radius, safety_radius=2.2 * robot_radius)
    for i in range(robots):
        a = 2 * math.pi * i / robots
        p = [rho * math.cos(a), rho * math.sin(a)]
        v = [0.0 - start_speed * math.cos(a), 0.0 - start_speed * math.sin(a)]
        doc["robots"].append({"start": [*p, *v], "reference": {
            "type": "line", "from": p, "to": [-p[0], -p[1]], "duration": travel}})
    return doc


def circle_swap_doc(robots: int, spacing: float = SPACING, min_circle: float = MIN_CIRCLE, speed: float = SPEED,
                    dt: float = DT, window: int = WINDOW) -> dict:
    """The scenario as a spec document (see the module docstring): :func:`circle_doc` at rest, on the
    circle of radius rho = max(min_circle, R spacing / (2 pi)) (m)."""
    rho = max(min_circle, robots * spacing / (2 * math.pi))
    return circle_doc(robots, rho, speed, dt=dt, window=window, name=f"circle-swap-{robots}")


def circle_swap_spec(robots: int, **kwargs) -> Spec:
    """:func:`circle_swap_doc` validated into a :class:`Spec`."""
    return parse_spec(circle_swap_doc(robots, **kwargs), source=f"circle-swap-{robots}")


def goals(spec: Spec) -> np.ndarray:
    """(R, 2) where each robot should end: its goal, or the end of its reference."""
    out = []
    for r in spec.robots:
        if r.goal is not None:
            out.append(r.goal)
        elif r.reference.type == "line":
            out.append(r.reference.end)
        else:
            out.append(r.reference(spec.duration)[0, :2])
    return np.array(out)


def run_metrics(x_true: np.ndarray, spec: Spec) -> dict:
    """The module docstring's metrics of one run's true states (R, K+1, n)."""
    dt, R = spec.dt, x_true.shape[0]
    p, v = x_true[:, :, :2], x_true[:, :, 2:4]
    if R > 1:
        i, j = np.triu_indices(R, 1)
        d = np.linalg.norm(p[i] - p[j], axis=-1)  # (pairs, K+1)
        dmin = float(d.min())
        inside = float(np.sum(np.any(d < spec.weights.safety_radius, axis=0)) * dt)
        collisions = int(np.sum(np.any(d < 2 * spec.weights.robot_radius, axis=1)))
    else:
        dmin, inside, collisions = math.inf, 0.0, 0
    at_goal = np.all(np.linalg.norm(p - goals(spec)[:, None], axis=-1) < GOAL_TOL, axis=0)
    makespan = float(np.argmax(at_goal) * dt) if at_goal.any() else math.nan
    path = float(np.linalg.norm(np.diff(p, axis=1), axis=-1).sum(axis=1).mean())
    T = (x_true.shape[1] - 1) * dt
    jerk = np.diff(v, n=2, axis=1) / dt ** 2
    peak = np.linalg.norm(v, axis=-1).max(axis=1)
    dj = T ** 3 / np.maximum(peak, 1e-12) ** 2 * np.sum(jerk ** 2, axis=(1, 2)) * dt
    ldj = float(np.mean(-np.log(np.maximum(dj, 1e-300))))
    return {"min_distance": dmin, "time_inside_r_star": inside, "collisions": collisions, "makespan": makespan,
            "path_length": path, "log_dimensionless_jerk": ldj}


def first_window(spec: Spec, radius: float):
    """The spec's first planning window with collision factors between robots in range at the start only."""
    starts = np.array([r.start[:2] for r in spec.robots])
    pairs = neighbour_pairs(starts, radius, spec.horizon) if spec.collisions and spec.n_robots > 1 else None
    return compile_spec(spec, collision_pairs=pairs)


def window_error(spec: Spec, comms: CommsSettings, iters: int = ERROR_ITERS) -> dict:
    """The distributed solve of the first window against GTSAM, per outer step: ``error`` (max abs over
    the values), ``messages`` (external messages sent so far, all robots), ``bytes`` (likewise).

    The window is the spec's first, with the factors between robots in range and the hinges linearised
    at GTSAM's solution: a loopy linear graph with one MAP. (On the nonlinear window GBP and GTSAM can
    stop in different local minima, both converged: see :func:`local_minima`.)"""
    from unigbp_bench.solvers.gtsam_backend import solve_gtsam_ir
    from unigbp_bench.solvers.gtsam_spec import solve_window

    g = first_window(spec, comms.radius)
    g = g.linearised(solve_window(g, spec=spec, covariances=False).values)  # the independent compilation's solution
    ref = solve_gtsam_ir(g, covariances=False)  # the frozen graph exists only as IR
    engine = DistributedGBP(g, spec.solver, comms=comms)
    errors: list[float] = []
    engine.solve(max_iters=iters, tol=0.0, covariances=False, raise_on_divergence=False,
                 callback=lambda it, mu: errors.append(float(np.max(np.abs(mu - ref.values)))))
    rep = engine.report()
    return {"error": np.array(errors), "messages": np.cumsum(rep["per_step_messages_external"].sum(axis=1)),
            "bytes": np.cumsum(rep["per_step_bytes_external"].sum(axis=1))}


def local_minima(spec: Spec, comms: CommsSettings) -> dict:
    """The nonlinear first window solved to convergence by distributed GBP (ideal network) and by GTSAM:
    their energies, iterations and the largest difference of their values."""
    from unigbp_bench.solvers.gtsam_spec import solve_gtsam

    engine = DistributedGBP(first_window(spec, comms.radius), spec.solver, comms=comms)
    sol = engine.solve(covariances=False)
    ref = solve_gtsam(engine.graph, spec=spec, covariances=False)
    return {"gbp_energy": engine.graph.energy(sol.values), "gtsam_energy": engine.graph.energy(ref.values),
            "gbp_converged": sol.converged, "gtsam_converged": ref.converged,
            "max_abs_difference": float(np.max(np.abs(sol.values - ref.values)))}


def configurations(sizes=SIZES, gammas=GAMMAS, radii=RADII, base: int = BASE_ROBOTS, spec: Spec | None = None):
    """The runs: (sweep, robots, gamma, radius); a given ``spec`` has a fixed team (no team sweep)."""
    robots = spec.n_robots if spec is not None else base
    out = [("gamma", robots, g, RADIUS) for g in gammas]
    out += [("radius", robots, 0.0, r) for r in radii]
    if spec is None:
        out += [("team", n, 0.0, RADIUS) for n in sizes]
    return out


def one_run(spec: Spec, gamma: float, radius: float, seed: int) -> dict:
    """One closed-loop run of the distributed controller; its metrics."""
    comms = dataclasses.replace(spec.comms, failure_rate=gamma, radius=radius, seed=seed)
    s = LoopSettings(policy="receding", window=min(WINDOW, spec.horizon), iters=ITERS, comms=comms)
    run = run_controller(spec, "gbp", s, seed)
    row = run_metrics(run.x_true, spec)
    row["bytes_external_per_robot_step"] = float(run.comms["bytes_external"].mean())
    row["neighbours_mean"] = float(run.comms["neighbours"].mean())
    row["seconds_per_step"] = run.seconds_per_step
    return row


def run_comms(out: Path, seeds: int = 2, spec: str | None = None, max_robots: int = 32, progress: bool = True,
              sizes=None, gammas=GAMMAS, radii=RADII, base_robots: int = BASE_ROBOTS) -> int:
    """Run the study (see the module docstring); write ``out/comms/``. Returns 0.

    ``sizes`` (default: 4, 8, ... doubling up to ``max_robots``), ``gammas``, ``radii`` and ``base_robots``
    (the team of the gamma and radius sweeps) change the sweeps; ``spec`` replaces the circle swap."""
    folder = Path(out) / "comms"
    given = load_spec(spec) if spec is not None else None
    if sizes is None:
        sizes = [n for n in SIZES if n <= max_robots]
        while sizes and sizes[-1] * 2 <= max_robots:
            sizes.append(sizes[-1] * 2)
    configs = configurations(sizes=sizes, gammas=gammas, radii=radii, base=base_robots, spec=given)
    specs, done = {}, {}  # a run shared by two sweeps (the base case) runs once
    rows = []
    with tqdm(total=len(configs) * seeds, desc="comms", unit="run", disable=not progress) as bar:
        for sweep, robots, gamma, radius in configs:
            sp = given if given is not None else specs.setdefault(robots, circle_swap_spec(robots))
            for seed in range(seeds):
                key = (robots, gamma, radius, seed)
                if key not in done:
                    done[key] = one_run(sp, gamma, radius, seed)
                rows.append({"sweep": sweep, "spec": sp.name, "robots": robots, "gamma": gamma, "radius": radius,
                             "seed": seed, **done[key]})
                bar.update(1)
    base = given if given is not None else specs.setdefault(base_robots, circle_swap_spec(base_robots))
    curves = {}
    for gamma in tqdm(gammas, desc="comms: first-window error", unit="gamma", disable=not progress):
        comms = dataclasses.replace(base.comms, failure_rate=gamma, radius=RADIUS)
        curves[gamma] = window_error(base, comms)
    minima = local_minima(base, dataclasses.replace(base.comms, radius=RADIUS))
    summary = summarise(rows)
    for r in summary:
        if r["sweep"] == "gamma":
            r["window_error"] = float(curves[r["gamma"]]["error"][-1])
    atomic_write_text(folder / "comms.csv", tables.csv_text(rows))
    figs = _figures(summary, curves, folder)
    atomic_write_text(folder / "comms.md", _markdown(base, summary, minima, seeds, figs, given is not None))
    print(f"comms: wrote {folder}/comms.md")
    return 0


METRICS = ("min_distance", "time_inside_r_star", "collisions", "makespan", "path_length", "log_dimensionless_jerk",
           "bytes_external_per_robot_step")


def summarise(rows: list[dict]) -> list[dict]:
    """Means over seeds per (sweep, robots, gamma, radius); ``makespan`` over the runs that reached the goals."""
    keys = []
    for r in rows:
        k = (r["sweep"], r["robots"], r["gamma"], r["radius"])
        if k not in keys:
            keys.append(k)
    out = []
    for k in keys:
        sel = [r for r in rows if (r["sweep"], r["robots"], r["gamma"], r["radius"]) == k]
        row = {"sweep": k[0], "robots": k[1], "gamma": k[2], "radius": k[3], "runs": len(sel)}
        for m in METRICS:
            vals = np.array([r[m] for r in sel], dtype=float)
            fin = vals[np.isfinite(vals)]
            row[m] = float(fin.mean()) if fin.size else math.nan
        out.append(row)
    return out


def _markdown(base: Spec, summary: list[dict], minima: dict, seeds: int, figs: list[Path], given: bool) -> str:
    short = {"min_distance": "min dist (m)", "time_inside_r_star": "inside r* (s)", "collisions": "collisions",
             "makespan": "makespan (s)", "path_length": "path (m)", "log_dimensionless_jerk": "LDJ",
             "bytes_external_per_robot_step": "ext. bytes/robot/step", "window_error": "window err vs GTSAM"}
    rows = []
    for r in summary:
        row = {"sweep": r["sweep"], "robots": r["robots"], "gamma": r["gamma"], "radius (m)": r["radius"]}
        row.update({short[m]: r[m] for m in METRICS})
        row[short["window_error"]] = r.get("window_error", "-")
        rows.append(row)
    if given:
        what = (f"Spec `{base.name}` ({base.n_robots} robots, {base.mode} mode, dt = {base.dt:g} s), receding window "
                f"N = {min(WINDOW, base.horizon)}")
    else:
        what = (f"Circle swap (robots on a circle of spacing {SPACING:g} m, at least {MIN_CIRCLE:g} m radius, swapping "
                f"to the antipodal point at {SPEED:g} m/s), planning mode with collision hinges, dt = {DT:g} s, "
                f"receding window N = {WINDOW}")
    md = ["# Distributed GBP as the network degrades", "",
          f"{what}, {ITERS} distributed GBP outer steps per half control step; r* = "
          f"{base.weights.safety_radius:g} m, collision = closer than {2 * base.weights.robot_radius:g} m. "
          f"Means over {seeds} seed(s) (noise and network faults); makespan over the runs that reached every goal "
          f"(within {GOAL_TOL:g} m; NaN: none did). Default radius {RADIUS:g} m. Bytes: canonical form, eta and the "
          "upper triangle of Lambda in float64. 'window err': the first window (hinges linearised at GTSAM's "
          f"solution: one MAP) solved by the distributed engine for {ERROR_ITERS} outer steps, max abs against GTSAM "
          "on the same graph.", "",
          tables.markdown(rows, digits=3), ""]
    same = abs(minima["gbp_energy"] - minima["gtsam_energy"]) <= 1e-9 * max(1.0, abs(minima["gtsam_energy"]))
    md += [f"The nonlinear first window ({base.name}, radius {RADIUS:g} m, no faults): distributed GBP stops at energy "
           f"{minima['gbp_energy']:.6g} (converged: {minima['gbp_converged']}), GTSAM at {minima['gtsam_energy']:.6g} "
           f"(converged: {minima['gtsam_converged']}), values up to {minima['max_abs_difference']:.3g} apart"
           + ("." if same else ": the window has more than one local minimum, hence the linearised window for the "
              "error curves."), ""]
    md += [f"![{f.stem}]({f.name})" for f in figs]
    return "\n".join(md) + "\n"


def _figures(summary: list[dict], curves: dict, folder: Path) -> list[Path]:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    paths = []
    panels = ("min_distance", "collisions", "makespan", "log_dimensionless_jerk", "bytes_external_per_robot_step")
    for sweep, xkey, xlabel in (("gamma", "gamma", "failure rate gamma"), ("radius", "radius", "radius (m)"),
                                ("team", "robots", "robots")):
        sel = [r for r in summary if r["sweep"] == sweep]
        if not sel:
            continue
        x = np.array([r[xkey] for r in sel], dtype=float)
        if sweep == "radius":
            finite = x[np.isfinite(x)]
            x = np.where(np.isinf(x), 2 * finite.max() if finite.size else 1.0, x)  # "inf" drawn at 2 x max
        fig, axes = plt.subplots(1, len(panels), figsize=(3.2 * len(panels), 3))
        for ax, m in zip(axes, panels, strict=True):
            ax.plot(x, [r[m] for r in sel], "o-")
            ax.set_xlabel(xlabel + (" (rightmost: unlimited)" if sweep == "radius" else ""))
            ax.set_title(m.replace("_", " "), fontsize=9)
            if sweep == "team":
                ax.set_xscale("log", base=2)
        fig.tight_layout()
        paths.append(atomic_savefig(fig, folder / f"comms_vs_{sweep}.png", dpi=100))
        plt.close(fig)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.5), sharey=True)
    for gamma, c in curves.items():
        err = np.maximum(c["error"], 1e-16)
        a.semilogy(np.arange(1, err.size + 1), err, label=f"gamma {gamma:g}")
        b.semilogy(np.maximum(c["messages"], 1), err, label=f"gamma {gamma:g}")
    a.set_xlabel("outer step (one chain pass + one exchange)")
    a.set_ylabel("max |distributed - GTSAM|")
    b.set_xlabel("external messages sent (all robots)")
    a.set_title("first window: error against GTSAM", fontsize=10)
    b.legend(fontsize=8)
    paths.append(atomic_savefig(fig, folder / "comms_error.png", dpi=100, bbox_inches="tight"))
    plt.close(fig)
    return paths
