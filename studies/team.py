"""Team-scale planning: scenarios by name, and ``unigbp-bench study team`` (the circle swap from 8 to 128 robots).

**Scenarios** and their **formulations**: :mod:`unigbp_bench.studies.scenarios`.

**The failure sweep** (:func:`run_failures`, ``unigbp-bench study team --failures``): gbpplanner's Table 2,
distributed GBP on their circle of 21 robots at 10 m/s in gbpplanner's formulation, failure rate gamma
in :data:`FAILURE_GAMMAS`, their collisions beside ours (``DIR/team/failures.md``, ``failures.csv``).

**The radius sweep** (:func:`run_radii`, ``unigbp-bench study team --radii``): gbpplanner's Table 1, 30 robots
on their circle, gamma 0, comms radius in :data:`TABLE1_RADII`, their makespan, distance and LDJ beside
ours per radius (``DIR/team/radii.md``, ``radii.csv``).

**The study.** Team sizes 8, 16, ... doubling up to ``max_robots``, ``seeds`` seeds, on one scenario,
gamma = ``GAMMA`` and communication radius ``RADIUS`` (m); controllers per team size:

* ``distributed``: distributed GBP (:class:`~unigbp_bench.control.gbp_distributed.DistributedRecedingGBP`),
  ``ITERS`` outer steps per half control step, each one chain pass and ``EXCHANGES`` exchanges of the hinge
  messages (a fixed per-step budget: gbpplanner's external rate at dt = 0.2 s); ``local_relinearisation``: each
  hinge relinearised at its variables' current means with no energy line search, gbpplanner's rule
  (:data:`LOCAL_RELINEARISATION`; default off: the engine's backtracking on the window's energy);
* ``centralised``: centralised GBP on the window with every pair's hinge, ``ITERS`` iterations of one chain
  pass and one update of the hinge messages (:class:`~unigbp_bench.control.gbp_receding.RecedingGBP`), up to
  ``centralised_max_robots``;
* ``exact``: the exact MAP of the distributed controller's windows (GTSAM,
  :class:`~unigbp_bench.control.exact_receding.ExactRecedingMAP` with the same comms radius), up to
  ``exact_max_robots``. Against ``distributed``, what differs is the inference only.

Metrics per run (:func:`~unigbp_bench.studies.comms.run_metrics`): gbpplanner's makespan (s), distance
travelled (m, mean per robot), log dimensionless jerk (over the run) and collisions (pairs ever closer
than 2 x robot radius); ours: min distance (m), time inside r* (s), external bytes per robot per control
step, wall time per control step (s). Outputs in ``DIR/team/``: ``team.csv`` (one row per run),
``team.md`` (means over seeds, the claims, gbpplanner's published numbers beside ours),
``team_vs_size.png``. Runs are cached (``DIR/team/.cache``): an interrupted study resumes.
"""

from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np

from unigbp_bench import tables
from unigbp_bench.cache import cached
from unigbp_bench.control import EXACT, LoopSettings, run_controller
from unigbp_bench.io import atomic_savefig, atomic_write_text
from unigbp_bench.solvers.kernels import compile_chain_kernels, compile_kernels
from unigbp_bench.spec import Spec
from unigbp_bench.studies.comms import run_metrics
from unigbp_bench.studies.scenarios import scenario_spec

CONTROLLERS = ("distributed", "centralised", "exact")
ITERS = 10  # GBP outer steps / iterations per half control step
#: Exchanges of the hinge messages per outer step of distributed GBP (``comms.external_iters``): 2 gives
#: gbpplanner's external rate at dt = 0.2 s (its 10 rounds of one internal and one external iteration per 0.1 s
#: step: 100 external rounds per second; here 10 outer steps x 2 exchanges per 0.2 s). A second chain pass per
#: outer step would change nothing (each is exact given the cross messages), so the internal count stays 1.
EXCHANGES = 2
RADIUS = 20.0  # m: communication radius (gbpplanner's smallest of Table 1)
GAMMA = 0.0
SIZES = (8, 16, 32, 64, 128)
#: distributed GBP relinearises each hinge at its variables' current means, as gbpplanner does: no
#: backtracking on the graph's energy (a sum over every robot's factors, not a local quantity)
LOCAL_RELINEARISATION = {"line_search": False, "relin_step": 1.0}
SAFETY_COLLISIONS = 0  # the claim: no pair closer than 2 x robot radius, in every run
MAKESPAN_RATIO = 1.25  # the claim: distributed GBP's makespan within this factor of the exact MAP's
SLOPE = 1.15  # the claim: log-log slope of time per step against team size
SOURCE = "Patwardhan, Murai, Davison, RA-L 2023 (gbpplanner)"
#: gbpplanner's published numbers (the source above); an independent reproduction could not reach them
#: with the released code.
PUBLISHED = {
    "table1": {"what": "Table 1: 30 robots, 100 m circle, comms radius 20-80 m", "robots": 30, "scenario": "circle",
               "makespan": (12.0, 14.8), "path_length": (103.8, 104.5), "log_dimensionless_jerk": (-9.02, -8.38)},
    "table2": {"what": "Table 2: 21 robots, 10 m/s, failure rate gamma 0..0.9", "robots": 21, "scenario": "circle",
               "collisions": "0 up to gamma 0.8, 1.6 at gamma 0.9"},
}
#: Table 2's failure rates, and its collisions at each (the statement above, per gamma)
FAILURE_GAMMAS = (0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6, 0.7, 0.8, 0.9)
PUBLISHED_FAILURE_COLLISIONS = {**dict.fromkeys(FAILURE_GAMMAS[:-1], 0.0), 0.9: 1.6}
#: Table 2's makespans (s) at 10 m/s per gamma (as transcribed from the paper in AU-Master-Thesis/thesis)
PUBLISHED_FAILURE_MAKESPAN = dict(zip(FAILURE_GAMMAS, (19.5, 20.3, 22.9, 25.7, 30.8, 35.6, 42.0, 51.3, 87.4, 146.9),
                                      strict=True))
#: Table 1's communication radii (m), and its makespan (s), distance (m) and LDJ at each (transcribed as above;
#: their scene has obstacles, ours none)
TABLE1_RADII = (20.0, 40.0, 60.0, 80.0)
PUBLISHED_RADII = {20.0: (12.0, 104.0, -9.02), 40.0: (12.3, 104.5, -8.76), 60.0: (12.7, 104.0, -8.38),
                   80.0: (14.8, 103.8, -8.47)}


def loop_settings(controller: str, spec: Spec, gamma: float = GAMMA, radius: float = RADIUS, seed: int = 0,
                  iters: int = ITERS, exchanges: int = EXCHANGES) -> tuple[str, LoopSettings]:
    """The registered controller name and loop settings of study controller ``controller`` (``exchanges``:
    the distributed controller's exchanges per outer step, :data:`EXCHANGES`)."""
    comms = dataclasses.replace(spec.comms, failure_rate=gamma, radius=radius, seed=seed)
    window = spec.horizon
    if controller == "distributed":
        return "gbp", LoopSettings(window=window, iters=iters,
                                   comms=dataclasses.replace(comms, external_iters=exchanges))
    if controller == "centralised":
        return "gbp", LoopSettings(window=window, iters=iters)
    if controller == "exact":
        return EXACT, LoopSettings(window=window, comms=comms)
    raise ValueError(f"unknown controller {controller!r}; one of {CONTROLLERS}")


_WARM: set = set()  # the controllers this process has run once (their kernels compiled or loaded)


def warm_up(controller: str, spec: Spec, settings: LoopSettings) -> None:
    """Run ``controller`` once for one control step on the spec's first two robots, so that a timed
    run does not count the one-off compilation (or cache load) of the engine's kernels."""
    if controller in _WARM:
        return
    small = dataclasses.replace(spec, robots=spec.robots[:2], duration=2 * spec.dt)
    run_controller(small, controller, settings, 0)
    _WARM.add(controller)


def team_run(spec: Spec, controller: str, seed: int, gamma: float, radius: float, iters: int,
             cache: Path | None = None, local_relinearisation: bool = False, exchanges: int = EXCHANGES) -> dict:
    """One closed-loop run's metrics (see the module docstring), cached under ``cache`` when given. Its
    wall time per control step leaves out the kernels' first compilation (:func:`warm_up`)."""
    name, s = loop_settings(controller, spec, gamma, radius, seed, iters, exchanges)
    if controller == "distributed" and local_relinearisation:
        spec = dataclasses.replace(spec, solver=spec.solver.replace(**LOCAL_RELINEARISATION))

    def compute() -> dict:
        warm_up(name, spec, s)
        run = run_controller(spec, name, s, seed)
        row = run_metrics(run.x_true, spec)
        row["bytes_external_per_robot_step"] = (float(run.comms["bytes_external"].mean()) if run.comms is not None
                                                else math.nan)
        row["seconds_per_step"] = run.seconds_per_step
        row["iterations_per_step"] = run.gbp_iterations / max(run.u.shape[1], 1)
        return row

    if cache is None:
        return compute()
    inputs = {"spec": spec.fingerprint(), "settings": dataclasses.asdict(s), "controller": name, "seed": seed}
    return cached(cache, f"team-{controller}-{spec.n_robots}-seed{seed}", inputs, compute)


METRICS = ("makespan", "path_length", "log_dimensionless_jerk", "collisions", "min_distance", "time_inside_r_star",
           "bytes_external_per_robot_step", "seconds_per_step", "iterations_per_step")
HEADERS = {"makespan": "makespan (s)", "path_length": "distance (m)", "log_dimensionless_jerk": "LDJ",
           "collisions": "collisions (pairs)", "min_distance": "min dist (m)", "time_inside_r_star": "inside r* (s)",
           "bytes_external_per_robot_step": "ext. bytes/robot/step", "seconds_per_step": "wall s/step",
           "iterations_per_step": "iters/step"}


def sizes_up_to(max_robots: int) -> list[int]:
    """8, 16, ... doubling up to ``max_robots`` (at least one size: ``max_robots`` below 8 gives it alone)."""
    out = [n for n in SIZES if n <= max_robots]
    return out or [max_robots]


def run_team(out: Path, seeds: int = 3, max_robots: int = 32, sizes=None, scenario: str = "circle-swap",
             formulation: str = "paper", controllers=CONTROLLERS, gamma: float = GAMMA, radius: float = RADIUS,
             iters: int = ITERS, exchanges: int = EXCHANGES, exact_max_robots: int = 32,
             centralised_max_robots: int = 16, duration=None, local_relinearisation: bool = False, overrides=(),
             executor: str = "local", jobs: int | None = None, scheduler: str | None = None,
             progress: bool = True) -> int:
    """Run the study (see the module docstring); write ``out/team/``. Returns 0, 1 when a claim fails.

    ``sizes`` (default :func:`sizes_up_to` ``max_robots``) are the team sizes; ``duration`` (s) cuts every
    run short (default: the scenario's); ``overrides`` (``--set KEY=VALUE`` texts) change every scenario spec.
    The runs go through :func:`unigbp_bench.executor.run_tasks`.
    """
    from unigbp_bench.executor import run_tasks

    folder = Path(out) / "team"
    cache = folder / ".cache"
    sizes = list(sizes) if sizes is not None else sizes_up_to(max_robots)
    limit = {"exact": exact_max_robots, "centralised": centralised_max_robots}
    specs = {}
    for n in sizes:
        sp = scenario_spec(scenario, n, formulation, overrides)
        specs[n] = sp if duration is None else dataclasses.replace(sp, duration=duration)
    keys = [(n, c, seed) for n in sizes for c in controllers if n <= limit.get(c, n) for seed in range(seeds)]
    tasks = [(specs[n], c, seed, gamma, radius, iters, cache, local_relinearisation, exchanges)
             for n, c, seed in keys]
    outcomes = run_tasks(team_run, tasks, executor=executor, jobs=jobs if jobs is not None else 1,
                         scheduler=scheduler, desc="team", progress=progress,
                         setup=compile_kernels,
                         warm=compile_chain_kernels)
    rows, failed = [], []
    for (n, c, seed), o in zip(keys, outcomes, strict=True):
        if o.ok:
            rows.append({"scenario": scenario, "formulation": formulation, "robots": n, "controller": c,
                         "seed": seed, "gamma": gamma, "radius": radius, **o.value})
        else:
            failed.append(f"{c} R={n} seed {seed}: {o.error}")
    summary = summarise(rows)
    claims = check_claims(rows, summary, specs[sizes[0]].dt)
    atomic_write_text(folder / "team.csv", tables.csv_text(rows))
    fig = _figure(summary, folder, seeds)
    relin = "local (no line search)" if local_relinearisation else "with the energy line search"
    md = _markdown(scenario, formulation, specs, summary, claims, seeds, gamma, radius, (iters, exchanges), fig,
                   failed, relin, overrides)
    atomic_write_text(folder / "team.md", md)
    for c in claims:
        print(f"team: {c['claim']}: compared {c['compared']}; largest {c['largest']}, tolerance {c['tolerance']}: "
              f"{'n/a (nothing ran to compare)' if c['holds'] is None else 'holds' if c['holds'] else 'DOES NOT HOLD'}")
    for f in failed:
        print(f"team: failed: {f}")
    print(f"team: wrote {folder}/team.md")
    return 0 if all(c["holds"] for c in claims if c["holds"] is not None) and not failed else 1


def _published_sweep(out: Path, kind: str, values, seeds: int, robots: int, scenario: str, formulation: str,
                     radius: float, iters: int, exchanges: int, duration, overrides, executor: str,
                     jobs: int | None, scheduler: str | None, progress: bool):
    """Distributed GBP at each value of ``kind`` (``"gamma"``, the failure rate, or ``"radius"``, the comms
    radius in m; the other one at ``radius`` / gamma 0), ``seeds`` seeds: gbpplanner's published sweeps.
    Returns (spec, rows per run, failed runs as lines)."""
    from unigbp_bench.executor import run_tasks

    spec = scenario_spec(scenario, robots, formulation, overrides)
    spec = spec if duration is None else dataclasses.replace(spec, duration=duration)
    keys = [(v, seed) for v in values for seed in range(seeds)]
    tasks = [(spec, "distributed", seed, v if kind == "gamma" else GAMMA, radius if kind == "gamma" else v, iters,
              Path(out) / "team" / ".cache", False, exchanges) for v, seed in keys]
    outcomes = run_tasks(team_run, tasks, executor=executor, jobs=jobs if jobs is not None else 1,
                         scheduler=scheduler, desc=f"team {kind} sweep", progress=progress, setup=compile_kernels,
                         warm=compile_chain_kernels)
    rows, failed = [], []
    for (v, seed), o, task in zip(keys, outcomes, tasks, strict=True):
        if o.ok:
            rows.append({"scenario": scenario, "formulation": formulation, "robots": robots,
                         "controller": "distributed", "seed": seed, "gamma": task[3], "radius": task[4], **o.value})
        else:
            failed.append(f"{kind} {v:g} seed {seed}: {o.error}")
    return spec, rows, failed


def _write_sweep(folder: Path, name: str, rows: list[dict], title: str, setup: str, table: list[dict],
                 failed: list[str]) -> None:
    atomic_write_text(folder / f"{name}.csv", tables.csv_text(rows))
    md = [f"# {title}", "", setup, "", tables.markdown(table), ""]
    if failed:
        md += ["## Failed runs", "", *[f"- {f}" for f in failed], ""]
    atomic_write_text(folder / f"{name}.md", "\n".join(md))


def _set_text(overrides) -> str:
    """The ``--set`` overrides a table's specs were made with, as a sentence ('' when none)."""
    return f" Spec overrides: {', '.join(f'`{t}`' for t in overrides)}." if overrides else ""


def _budget_text(iters: int, exchanges: int) -> str:
    """The distributed controller's per-step budget, as the tables say it."""
    return (f"{iters} outer steps per half control step (a chain pass and {exchanges} exchange"
            f"{'s' if exchanges != 1 else ''} of the hinge messages each)")


def _sweep_setup(spec: Spec, scenario: str, formulation: str, robots: int, iters: int, exchanges: int, seeds: int,
                 what: str, overrides=()) -> str:
    return (f"Scenario `{scenario}` ({formulation} formulation), {robots} robots, dt = {spec.dt:g} s, window N = "
            f"{spec.horizon} steps ({len(spec.planner.variable_steps(spec.horizon))} state variables), hinge "
            f"distance {spec.hinge_distance():g} m (sigma {spec.weights.sigma_collision:g}), collision = closer than "
            f"{2 * spec.weights.robot_radius:g} m; distributed GBP, {_budget_text(iters, exchanges)}; "
            f"{seeds} seed(s) per {what}.{_set_text(overrides)} "
            f"Published: {SOURCE} (not confirmed: an independent reproduction could not reach these numbers "
            "with the released code).")


def run_failures(out: Path, seeds: int = 3, gammas=FAILURE_GAMMAS, robots: int | None = None,
                 scenario: str | None = None, formulation: str = "gbpplanner", radius: float = RADIUS,
                 iters: int = ITERS, exchanges: int = EXCHANGES, duration=None, overrides=(), executor: str = "local",
                 jobs: int | None = None, scheduler: str | None = None, progress: bool = True) -> int:
    """gbpplanner's Table 2 failure sweep (see the module docstring): distributed GBP, ``robots`` (default
    Table 2's 21) on ``scenario`` (default theirs, ``circle``) at each failure rate in ``gammas``, ``seeds``
    seeds; writes ``out/team/failures.md`` and ``failures.csv``. Returns 0, 1 when a run failed."""
    t2 = PUBLISHED["table2"]
    robots, scenario = robots or t2["robots"], scenario or t2["scenario"]
    folder = Path(out) / "team"
    spec, rows, failed = _published_sweep(out, "gamma", gammas, seeds, robots, scenario, formulation, radius, iters,
                                          exchanges, duration, overrides, executor, jobs, scheduler, progress)
    table = [{"gamma": m["gamma"], "runs": m["runs"], "collisions (mean)": m["collisions"],
              "collisions (worst seed)": m["collisions_worst"],
              "published collisions": PUBLISHED_FAILURE_COLLISIONS.get(m["gamma"], "-"),
              "min dist (m)": m["min_distance"], "reached goals": m["reached"], "makespan (s)": m["makespan"],
              "published makespan": PUBLISHED_FAILURE_MAKESPAN.get(m["gamma"], "-"),
              "wall s/step": m["seconds_per_step"]}
             for m in summarise(rows, by=("gamma",))]
    setup = (_sweep_setup(spec, scenario, formulation, robots, iters, exchanges, seeds, "failure rate gamma",
                          overrides)
             + f" Comms radius {radius:g} m; each control step round(gamma R) robots, drawn at random, have every "
             f"external link off (gbpplanner's failure model). {t2['what']}: collisions {t2['collisions']}.")
    _write_sweep(folder, "failures", rows, "gbpplanner's Table 2: distributed GBP as the network fails", setup,
                 table, failed)
    for r in table:
        print(f"team failures: gamma {r['gamma']:g}: collisions {r['collisions (mean)']:g} (worst "
              f"{r['collisions (worst seed)']}), published {r['published collisions']}")
    for f in failed:
        print(f"team failures: failed: {f}")
    print(f"team failures: wrote {folder}/failures.md")
    return 1 if failed else 0


def run_radii(out: Path, seeds: int = 3, radii=TABLE1_RADII, robots: int | None = None, scenario: str | None = None,
              formulation: str = "gbpplanner", iters: int = ITERS, exchanges: int = EXCHANGES, duration=None,
              overrides=(), executor: str = "local", jobs: int | None = None, scheduler: str | None = None,
              progress: bool = True) -> int:
    """gbpplanner's Table 1 radius sweep: distributed GBP, ``robots`` (default Table 1's 30) on ``scenario``
    (default theirs, ``circle``), gamma 0, at each communication radius in ``radii`` (m), ``seeds`` seeds;
    their makespan, distance and LDJ beside ours (per radius; their range at a radius of none of theirs);
    writes ``out/team/radii.md`` and ``radii.csv``.
    Returns 0, 1 when a run failed."""
    t1 = PUBLISHED["table1"]
    robots, scenario = robots or t1["robots"], scenario or t1["scenario"]
    folder = Path(out) / "team"
    spec, rows, failed = _published_sweep(out, "radius", radii, seeds, robots, scenario, formulation, RADIUS, iters,
                                          exchanges, duration, overrides, executor, jobs, scheduler, progress)

    def published(rad: float, i: int, m: str):
        """Table 1's value of metric i at radius ``rad``, else its range over the radii."""
        if rad in PUBLISHED_RADII:
            return PUBLISHED_RADII[rad][i]
        lo, hi = t1[m]
        return f"{lo:g}" if lo == hi else f"{lo:g} to {hi:g}"

    table = [{"radius (m)": m["radius"], "runs": m["runs"], "reached goals": m["reached"],
              "makespan (s)": m["makespan"], "published makespan": published(m["radius"], 0, "makespan"),
              "distance (m)": m["path_length"], "published distance": published(m["radius"], 1, "path_length"),
              "LDJ": m["log_dimensionless_jerk"], "published LDJ": published(m["radius"], 2, "log_dimensionless_jerk"),
              "collisions (mean)": m["collisions"], "collisions (worst seed)": m["collisions_worst"],
              "min dist (m)": m["min_distance"], "wall s/step": m["seconds_per_step"]}
             for m in summarise(rows, by=("radius",))]
    setup = (_sweep_setup(spec, scenario, formulation, robots, iters, exchanges, seeds, "communication radius",
                          overrides)
             + f" Gamma 0. {t1['what']}, per radius as transcribed from the paper in AU-Master-Thesis/thesis; "
             "their scene also has obstacles, which this toolkit does not model. Makespan: the time every robot is "
             "within 0.5 m of its goal, over the runs that got there; LDJ as in team.md.")
    _write_sweep(folder, "radii", rows, "gbpplanner's Table 1: distributed GBP against the communication radius",
                 setup, table, failed)
    for r in table:
        print(f"team radii: radius {r['radius (m)']:g} m: makespan {r['makespan (s)']:.3g} s (published "
              f"{r['published makespan']}), distance {r['distance (m)']:.4g} m (published {r['published distance']}), "
              f"LDJ {r['LDJ']:.3g} (published {r['published LDJ']}), collisions {r['collisions (mean)']:g}")
    for f in failed:
        print(f"team radii: failed: {f}")
    print(f"team radii: wrote {folder}/radii.md")
    return 1 if failed else 0


def summarise(rows: list[dict], by=("robots", "controller")) -> list[dict]:
    """Means over seeds per value of the fields ``by``, in the rows' order; makespan over the runs that
    reached every goal (``reached`` of them); ``collisions_worst``: the worst seed's collisions."""
    keys = list(dict.fromkeys(tuple(r[f] for f in by) for r in rows))
    out = []
    for k in keys:
        sel = [r for r in rows if tuple(r[f] for f in by) == k]
        row = {**dict(zip(by, k, strict=True)), "runs": len(sel)}
        for m in METRICS:
            vals = np.array([r[m] for r in sel], dtype=float)
            fin = vals[np.isfinite(vals)]
            row[m] = float(fin.mean()) if fin.size else math.nan
        row["collisions_worst"] = max(r["collisions"] for r in sel)
        row["reached"] = int(sum(np.isfinite(r["makespan"]) for r in sel))
        out.append(row)
    return out


def slope(sizes, seconds) -> float:
    """The least-squares slope of log(seconds) against log(sizes) (NaN for fewer than two sizes)."""
    x, y = np.log(np.asarray(sizes, float)), np.log(np.asarray(seconds, float))
    if x.size < 2:
        return math.nan
    return float(np.polyfit(x, y, 1)[0])


def check_claims(rows: list[dict], summary: list[dict], dt: float) -> list[dict]:
    """The issue's claims on what ran: each ``claim``, ``compared``, ``largest``, ``tolerance``, ``holds``
    (None: nothing to compare)."""
    out = []
    dist = [r for r in rows if r["controller"] == "distributed"]
    worst = max((r["collisions"] for r in dist), default=None)
    out.append({"claim": "distributed GBP: pairs closer than 2 x robot radius, every run",
                "compared": f"{len(dist)} runs", "largest": worst, "tolerance": SAFETY_COLLISIONS,
                "holds": None if worst is None else worst <= SAFETY_COLLISIONS})
    by = {(r["robots"], r["controller"]): r for r in summary}
    ratios = [(n, by[(n, "distributed")]["makespan"] / by[(n, "exact")]["makespan"])
              for n, c in by if c == "exact" and (n, "distributed") in by]
    finite = [(n, q) for n, q in ratios if np.isfinite(q)]
    largest = max(finite, key=lambda t: t[1]) if finite else None
    unreached = [n for n, q in ratios if not np.isfinite(q)]
    out.append({"claim": "makespan of distributed GBP / exact MAP (means over seeds)",
                "compared": f"team sizes {[n for n, _ in ratios]}" + (f" (no makespan at {unreached})" if unreached
                                                                      else ""),
                "largest": None if largest is None else f"{largest[1]:.3f} at R = {largest[0]}",
                "tolerance": MAKESPAN_RATIO,
                "holds": None if not ratios else (not unreached and largest[1] <= MAKESPAN_RATIO)})
    d = sorted((r["robots"], r["seconds_per_step"]) for r in summary if r["controller"] == "distributed")
    k = slope([n for n, _ in d], [s for _, s in d])
    out.append({"claim": "log-log slope of distributed GBP's wall time per step against team size",
                "compared": f"team sizes {[n for n, _ in d]}", "largest": f"{k:.3f}", "tolerance": SLOPE,
                "holds": None if not np.isfinite(k) else k <= SLOPE})
    at64 = [s for n, s in d if n == 64]
    out.append({"claim": "distributed GBP's wall time per step at 64 robots (s)", "compared": "R = 64",
                "largest": f"{at64[0]:.3f}" if at64 else None, "tolerance": dt,
                "holds": None if not at64 else at64[0] <= dt})
    return out


def published_rows(scenario: str, summary: list[dict]) -> list[dict]:
    """gbpplanner's Table 1 numbers beside ours where the configuration matches (the same scenario and team)."""
    t = PUBLISHED["table1"]
    out = []
    for m in ("makespan", "path_length", "log_dimensionless_jerk"):
        lo, hi = t[m]
        ours = [r for r in summary if r["robots"] == t["robots"] and scenario == t["scenario"]
                and r["controller"] == "distributed"]
        v = ours[0][m] if ours else math.nan
        dev = 0.0 if lo <= v <= hi else (min(abs(v - lo), abs(v - hi)) if np.isfinite(v) else math.nan)
        out.append({"metric": HEADERS[m], "published (Table 1)": f"{lo:g}" if lo == hi else f"{lo:g} to {hi:g}",
                    "ours (distributed, same configuration)": v if ours else "not run",
                    "outside their range by": dev if ours else "-"})
    return out


def _markdown(scenario, formulation, specs, summary, claims, seeds, gamma, radius, budget, fig, failed,
              relin: str, overrides=()) -> str:
    """team.md; ``budget``: (iters, exchanges) of the GBP controllers."""
    sp, (iters, exchanges) = next(iter(specs.values())), budget
    rows = [{"robots": r["robots"], "controller": r["controller"], "runs": r["runs"], "reached goals": r["reached"],
             **{HEADERS[m]: r[m] for m in METRICS}, "collisions, worst seed": r["collisions_worst"]} for r in summary]
    md = ["# Team-scale planning: distributed GBP, centralised GBP and the exact MAP", "",
          f"Scenario `{scenario}` ({formulation} formulation), team sizes {sorted(specs)}, dt = {sp.dt:g} s, "
          f"receding window N = {sp.horizon} steps ({len(sp.planner.variable_steps(sp.horizon))} state variables), "
          f"hinge distance {sp.hinge_distance():g} m (sigma {sp.weights.sigma_collision:g}), collision = closer "
          f"than {2 * sp.weights.robot_radius:g} m. Distributed GBP: comms radius {radius:g} m, gamma {gamma:g}, "
          f"{_budget_text(iters, exchanges)}, relinearised {relin}; centralised GBP: every pair's "
          f"hinge, {iters} iterations (a chain pass and one update of the hinge messages each); "
          f"exact: GTSAM's MAP of the distributed controller's windows. Means over {seeds} seed(s) (seeds 0.."
          f"{seeds - 1}: sensor noise and network faults); makespan over the runs that reached every goal "
          "(within 0.5 m). LDJ: -ln(T^3 / v_peak^2 * integral |d^2 v/dt^2|^2 dt) per robot over the run, mean "
          f"(higher is smoother). Wall time per control step on the machine that ran it.{_set_text(overrides)}", "",
          tables.markdown(rows), "", "## Claims", "",
          tables.markdown([{"claim": c["claim"], "compared": c["compared"], "largest": c["largest"],
                                  "tolerance": c["tolerance"],
                                  "holds": "n/a" if c["holds"] is None else ("yes" if c["holds"] else "**no**")}
                                 for c in claims]), "",
          f"## gbpplanner's published numbers ({SOURCE})", "",
          "Not confirmed: an independent reproduction could not reach these numbers with the released code. "
          "Theirs is gbpplanner's formulation (10 s horizon, goal-directed horizon prior, constant-velocity "
          f"dynamics); ours here is the `{formulation}` formulation.", "",
          tables.markdown(published_rows(scenario, summary)), "",
          f"{PUBLISHED['table2']['what']}: collisions {PUBLISHED['table2']['collisions']} (not run here).", ""]
    if failed:
        md += ["## Failed runs", "", *[f"- {f}" for f in failed], ""]
    md += [f"![{fig.name}]({fig.name})", ""]
    return "\n".join(md)


def _figure(summary: list[dict], folder: Path, seeds: int) -> Path:
    from unigbp_bench.studies.figures import DPI, figure_style, layer_widths

    widths = layer_widths(CONTROLLERS)  # coinciding controllers (centralised = distributed) stay visible
    with figure_style() as plt:
        fig, axes = plt.subplots(1, 3, figsize=(13, 3.8))
        panels = (("seconds_per_step", "wall time per control step (s)", True),
                  ("min_distance", "closest approach (m)", False), ("makespan", "makespan (s)", False))
        for ax, (m, label, log) in zip(axes, panels, strict=True):
            for c in CONTROLLERS:
                pts = sorted((r["robots"], r[m]) for r in summary if r["controller"] == c)
                if pts:
                    ax.plot(*zip(*pts, strict=True), "o-", lw=widths[c], label=c)
            ax.set_xscale("log", base=2)
            if log:
                ax.set_yscale("log")
            ax.set_xlabel("team size (robots)")
            ax.set_ylabel(label)
        axes[-1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.suptitle(f"team study: means over {seeds} seed(s)")
        fig.tight_layout()
    path = atomic_savefig(fig, folder / "team_vs_size.png", dpi=DPI, bbox_inches="tight")
    plt.close(fig)
    return path
