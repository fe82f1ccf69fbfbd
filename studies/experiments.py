"""The paper's three experiments in closed loop: ``unigbp-bench study {exp1,exp2,exp3,all}``.

exp1: circles, tracking (GBP vs LQR); exp2: circles, planning with collision factors; exp3: crossing
lines, planning; or any spec file (``study PATH.toml``, written to ``DIR/<file stem>/``). Each runs the
GBP controller and the classical KF -> LQR stacks (and, in planning mode, the modular planner -> KF ->
LQR stack) on the same noise draws for K seeds, and writes to ``DIR/<study>/``:

* ``metrics.csv``, ``metrics.md``: docs/model.md#7-metrics per robot and controller, mean and standard
  deviation over seeds; for exp1 the paper's Table I row beside ours, labelled as the paper's;
* ``trajectories.npz``: ``t`` (K+1,), ``ref`` (R, K+1, n) and per controller C: ``C_x_true``
  (R, K+1, n), ``C_u`` (R, K, m), ``C_x_est`` (R, K+1, n), ``C_plan`` (R, K+1, n) (seed 0), to
  recompute every metric (C in gbp, lqr, dlqr, modular, dlqr-optuna);
* figures: trajectories vs reference, inputs, tracking error, inter-robot distance, closest approach.

exp1 also checks docs/model.md#t2 in closed loop: with noise-free sensing the GBP inputs equal the
finite-horizon LQR's, measured per iteration budget and schedule (``equivalence.json``).
"""

from __future__ import annotations

import dataclasses
import json
from collections.abc import Callable
from pathlib import Path

import numpy as np
from tqdm import tqdm

from unigbp_bench import tables
from unigbp_bench.cache import MISSING, cache_key, cached, entry_path, load, write_entry
from unigbp_bench.control import (
    CONTROLLERS,
    MODULAR,
    LoopSettings,
    Run,
    n_steps,
    noise_free,
    references,
    run_controller,
)
from unigbp_bench.executor import Outcome, in_process, run_tasks
from unigbp_bench.io import atomic_savez, atomic_write_text, printable
from unigbp_bench.solvers.kernels import compile_chain_kernels, compile_kernels
from unigbp_bench.spec import Spec, load_spec
from unigbp_bench.studies import tuning
from unigbp_bench.studies.metrics import (
    ARRIVAL_TOL,
    METRICS,
    TEAM_METRICS,
    TRACKING_METRICS,
    metrics,
    team_rows,
)

STUDIES = {
    "exp1": {"spec": "exp1", "controllers": ("gbp", "lqr", "dlqr"), "tune": True,
             "settings": LoopSettings(policy="receding", window=50, iters=None, schedule="sweep"),
             "title": "Experiment 1: circles, tracking"},
    "exp2": {"spec": "exp2", "controllers": ("gbp", "lqr", "dlqr", MODULAR),
             "settings": LoopSettings(policy="receding", window=50, iters=None, schedule="cluster"),
             "title": "Experiment 2: circles, planning with collision factors"},
    "exp3": {"spec": "exp3", "controllers": ("gbp", "lqr", "dlqr", MODULAR),
             "settings": LoopSettings(policy="receding", window=50, iters=None, schedule="cluster"),
             "title": "Experiment 3: crossing lines, planning with collision factors"},
}

#: The paper's Table I (Experiment 1), reported beside ours; the paper does not define its metrics.
PAPER_TABLE_I = {
    "gbp": {"rmse": 0.1370, "max_error": 1.0207, "iae": 0.4096, "total_effort": 33.2126, "avg_effort": 2.3438},
    "lqr": {"rmse": 0.1362, "max_error": 1.0219, "iae": 0.5377, "total_effort": 38.3474, "avg_effort": 2.7097},
}

STUDY_SEEDS = 5  # default noise seeds of a study (`study --seeds`, the report's studies)

#: The controllers that solve a window per step (GBP, the modular stack's GTSAM planner): a study's
#: longest runs, handed to the executor first.
ITERATIVE = ("gbp", MODULAR)


def equivalence_check(spec: Spec, window: int, seed: int = 0) -> dict:
    """T2 in closed loop: max |u_GBP - u_LQR| over the run with noise-free sensing, per budget."""
    nf = noise_free(spec)
    lqr = run_controller(nf, "lqr", LoopSettings(window=window), seed)
    out = {}
    for schedule, budgets in (("flood", (1, 2, 5, 20, None)), ("sweep", (1, None))):
        for iters in budgets:
            s = LoopSettings(window=window, iters=iters, schedule=schedule)
            g = run_controller(nf, "gbp", s, seed)
            out[f"{schedule}/{'converged' if iters is None else iters}"] = float(np.abs(g.u - lqr.u).max())
    return out


def _run_entry(spec: Spec, controller: str, s: LoopSettings, seed: int, cache: Path):
    """The cache entry of one study run: (file, key, inputs)."""
    inputs = {"spec": spec.fingerprint(), "settings": dataclasses.asdict(s), "controller": controller,
              "seed": seed}
    key = cache_key("study-run", inputs)
    return entry_path(cache, f"{controller}-seed{seed}", key), key, inputs


def stored_run(spec: Spec, controller: str, s: LoopSettings, seed: int, cache: Path) -> Run | None:
    """The stored result of :func:`cached_run` with these inputs and this code, or None."""
    f, key, _ = _run_entry(spec, controller, s, seed, cache)
    z = load(f, key)
    if z is MISSING:
        return None
    return Run(controller, z["x_true"], z["u"], z["x_est"], z["seconds_per_step"], z["gbp_iterations"],
               ref=z["ref"], plan=z["plan"], z=z["z"], x_filt=z.get("x_filt"))


def cached_run(spec: Spec, controller: str, s: LoopSettings, seed: int, cache: Path, progress=None) -> Run:
    """``run_controller``, or its stored result when the same spec, settings, controller and seed ran
    before with the same code (:mod:`unigbp_bench.cache`): an interrupted study resumes without redoing
    finished runs."""
    run = stored_run(spec, controller, s, seed, cache)
    if run is not None:
        if progress is not None:
            progress.update(n_steps(spec))
        return run
    run = run_controller(spec, controller, s, seed, progress)
    z = {"x_true": run.x_true, "u": run.u, "x_est": run.x_est, "seconds_per_step": run.seconds_per_step,
         "gbp_iterations": run.gbp_iterations, "ref": run.ref, "plan": run.plan, "z": run.z}
    if run.x_filt is not None:
        z["x_filt"] = run.x_filt
    f, key, inputs = _run_entry(spec, controller, s, seed, cache)
    write_entry(f, key, z, {"what": "study-run", "inputs": inputs})
    return run


def _study_inputs(spec: Spec, s: LoopSettings) -> dict:
    return {"spec": spec.fingerprint(), "settings": dataclasses.asdict(s)}


#: Planning specs with at most this many robots run GBP with the ``cluster`` schedule (exact on the
#: time chain, (R n)^3 per step); larger teams with ``sweep``, 2 iterations per half step.
CLUSTER_ROBOTS = 8


def study_config(name_or_path, overrides=()) -> tuple[str, dict, Spec]:
    """The folder name, settings and spec of a study: a shipped study (``exp1``..``exp3``) or any spec.

    Any other spec path runs every controller (``modular`` too in planning mode): receding window
    N = min(time.horizon, 50), GBP converged each step (planning mode: the ``cluster`` schedule, as
    exp2 / exp3, for teams of up to ``CLUSTER_ROBOTS``; larger teams 2 sweep iterations per half
    step); its folder is the spec file's stem (``<stem>-file`` when the stem is a shipped study's
    name, so that ``study ./exp1.toml`` and ``study exp1`` never share a folder). ``overrides`` are
    ``--set KEY=VALUE`` texts.

    Raises
    ------
    SpecError
        When the spec cannot be read (one line naming the file and key).
    """
    if str(name_or_path) in STUDIES:
        cfg = STUDIES[str(name_or_path)]
        return str(name_or_path), cfg, load_spec(cfg["spec"], overrides)
    spec = load_spec(name_or_path, overrides)
    planning = spec.mode == "planning"
    small = spec.n_robots <= CLUSTER_ROBOTS
    settings = LoopSettings(policy="receding", window=min(spec.horizon, 50),
                            iters=None if (small or not planning) else 2,
                            schedule="cluster" if (planning and small) else "sweep")
    cfg = {"spec": str(name_or_path), "controllers": CONTROLLERS + ((MODULAR,) if planning else ()),
           "settings": settings, "title": f"{spec.name}: closed loop, {spec.mode} mode"}
    stem = Path(str(name_or_path)).name
    stem = stem[:-5] if stem.endswith(".toml") else stem
    # a spec file named like a shipped study (./exp1.toml) must not write into that study's folder
    return (f"{stem}-file" if stem in STUDIES else stem), cfg, spec


def _background(fn, threaded: bool):
    """``fn`` started in a thread of this process when ``threaded``; returns a function that waits for its
    value (and raises what it raised). Not threaded: ``fn`` runs when the value is asked for."""
    if not threaded:
        return fn
    import threading

    box = {}

    def target():
        try:
            box["value"] = fn()
        except BaseException as e:  # handed to the caller of result()
            box["error"] = e

    thread = threading.Thread(target=target, daemon=True)  # an interrupted run does not wait for it
    thread.start()

    def result():
        thread.join()
        if "error" in box:
            raise box["error"]
        return box["value"]

    return result


def run_study(name: str, out: Path, seeds: int = 1, progress: bool = True, duration: float | None = None,
              overrides=(), executor: str = "local", jobs: int = 1, scheduler: str | None = None,
              carry: str = "past", figures: list | None = None) -> dict:
    """Run one study; returns its summary (also written to ``out/<name>/``).

    ``name`` is a shipped study or a spec path (:func:`study_config`); ``duration`` (s) shortens the
    closed-loop run (default: the spec's ``time.duration``); ``overrides`` are ``--set KEY=VALUE``
    texts applied to the spec; ``carry`` is the GBP controller's :attr:`LoopSettings.carry` ("belief": the
    double-counting ablation, said so in ``metrics.md``). The runs (seed x controller) are independent tasks of
    :func:`unigbp_bench.executor.run_tasks` (``executor``, ``jobs``, ``scheduler``; by default one after
    the other in this process). ``figures``, a list: the figures are not drawn here but their
    :func:`~unigbp_bench.studies.figures.study_figures` arguments appended to it, for the caller to draw
    (the report draws them as parallel tasks); ``metrics.md`` names them all the same.
    """
    return run_study_batch([name], out, seeds, progress, duration, overrides, executor, jobs, scheduler, carry,
                           figures)[0]


@dataclasses.dataclass
class StudyPlan:
    """A study's runs before they run (:func:`plan_study`): its config, its (seed, controller) cases with
    the arguments of :func:`cached_run` and the runs stored earlier, and the work its summary waits for
    (the Optuna tuning, exp1's noise-free T2 check) as functions not yet called."""

    name: str
    cfg: dict
    spec: Spec
    folder: Path
    controllers: dict  # label -> (spec, controller); dlqr-optuna is added once tuned
    cases: list  # (seed, label), in the tables' order
    tasks: list  # cached_run's arguments per case (None: dlqr-optuna, whose spec the tuning gives)
    stored: list  # the stored Run per case, or None
    seeds: int
    overrides: tuple
    tune: Callable | None = None
    equivalence: Callable | None = None


def plan_study(name: str, out: Path, seeds: int = 1, duration: float | None = None, overrides=(),
               carry: str = "past") -> StudyPlan:
    """The :class:`StudyPlan` of one study (see :func:`run_study` for the arguments); runs nothing."""
    name, cfg, spec = study_config(name, overrides)
    if duration is not None:
        spec = dataclasses.replace(spec, duration=duration)
    s = dataclasses.replace(cfg["settings"], carry=carry)
    cfg = {**cfg, "settings": s}
    folder = Path(out) / name
    cache = folder / ".cache"
    controllers = {c: (spec, c) for c in cfg["controllers"]}
    tune = None
    if cfg.get("tune") and tuning.available():
        def tune():
            return cached(cache, "optuna", _study_inputs(spec, s), lambda: tuning.tune_dlqr(spec, s))
    labels = [*controllers, *(["dlqr-optuna"] if tune is not None else [])]
    cases = [(seed, label) for seed in range(seeds) for label in labels]
    tasks = [(*controllers[label], s, seed, cache) if label in controllers else None for seed, label in cases]
    # the finished runs are read here; only the missing ones go to the executor (no pool for a rerun)
    stored = [stored_run(*t) if t is not None else None for t in tasks]
    equivalence = (lambda: cached(cache, "equivalence", _study_inputs(spec, s),
                                  lambda: equivalence_check(spec, s.window))) if name == "exp1" else None
    return StudyPlan(name, cfg, spec, folder, controllers, cases, tasks, stored, seeds, tuple(overrides), tune,
                     equivalence)


def run_study_batch(names, out: Path, seeds: int = 1, progress: bool = True, duration: float | None = None,
                    overrides=(), executor: str = "local", jobs: int = 1, scheduler: str | None = None,
                    carry: str = "past", figures: list | None = None) -> list[dict]:
    """:func:`run_study` for several studies, their missing runs handed to the executor as one batch (no
    worker waits for one study's last run before the next study's start); returns their summaries.

    The iterative controllers' runs (tens of times the others') go first, so that the workers do not end
    on one long run each. The Optuna tuning and exp1's noise-free T2 check run in a thread of this
    process meanwhile (with worker processes this process only waits for them; in this process they
    run after them), and the tuned dlqr's runs (a few milliseconds a step) here after them.
    """
    plans = [plan_study(n, out, seeds, duration, overrides, carry) for n in names]
    # (plan, case) of every run to compute: not stored, not waiting for the tuning
    missing = [(p, i) for p, plan in enumerate(plans) for i, task in enumerate(plan.tasks)
               if task is not None and plan.stored[i] is None]
    missing.sort(key=lambda pi: plans[pi[0]].cases[pi[1]][1] not in ITERATIVE)  # stable: in order otherwise
    threaded = not in_process(executor, jobs, len(missing))
    waits = [(_background(plan.tune, threaded) if plan.tune else None,
              _background(plan.equivalence, threaded) if plan.equivalence else None) for plan in plans]
    weights = [n_steps(plans[p].spec) for p, _ in missing]
    with tqdm(total=sum(weights), desc=", ".join(plan.name for plan in plans), unit="step", disable=not progress,
              mininterval=1.0) as bar:
        ran = run_tasks(cached_run, [plans[p].tasks[i] for p, i in missing], executor=executor, jobs=jobs,
                        scheduler=scheduler, retries=0, bar=bar, weight=weights, inline_progress=True,
                        setup=compile_kernels, warm=compile_chain_kernels) if missing else []
    outcomes = [[Outcome(i, value=r) for i, r in enumerate(plan.stored)] for plan in plans]
    for (p, i), o in zip(missing, ran, strict=True):
        outcomes[p][i] = o
    return [finish_study(plan, outs, tune, equivalence, figures)
            for plan, outs, (tune, equivalence) in zip(plans, outcomes, waits, strict=True)]


def finish_study(plan: StudyPlan, outcomes: list, tune=None, equivalence=None, figures: list | None = None) -> dict:
    """A planned study's tables, arrays and figures from its runs' outcomes (one per case; the tuned dlqr's
    are run here); ``tune`` and ``equivalence`` wait for those results. Returns the summary."""
    name, cfg, spec, folder, seeds, overrides = plan.name, plan.cfg, plan.spec, plan.folder, plan.seeds, plan.overrides
    s, cache = cfg["settings"], folder / ".cache"
    K = n_steps(spec)
    ref = references(spec, K)
    controllers = dict(plan.controllers)
    tuned = tune() if tune is not None else None
    if tuned is not None:
        controllers["dlqr-optuna"] = (tuning.scaled(spec, tuned["q_scale"], tuned["r_scale"]), "dlqr")
    per = {c: [] for c in controllers}
    first = {}
    for (seed, label), task, o in zip(plan.cases, plan.tasks, outcomes, strict=True):
        if task is None:  # the tuned dlqr: its spec is known now
            o = Outcome(0, value=cached_run(*controllers[label], s, seed, cache))
        if not o.ok:
            raise RuntimeError(f"{name}: {label}, seed {seed}: {o.error}")
        run = o.value
        run.controller = label
        per[label].append(metrics(run, spec, ref))
        if seed == 0:
            first[label] = run
    rows = []
    for c, runs in per.items():
        for i in range(spec.n_robots):
            row = {"controller": c, "robot": i + 1}
            for key in METRICS:
                vals = np.array([r[i][key] for r in runs])
                row[key] = float(vals.mean())
                row[f"{key}_std"] = float(vals.std())
            rows.append(row)
    team = team_rows(per)
    arrays = {"t": spec.dt * np.arange(K + 1), "ref": ref}
    for c, run in first.items():
        arrays.update({f"{c}_x_true": run.x_true, f"{c}_u": run.u, f"{c}_x_est": run.x_est, f"{c}_plan": run.plan})
    atomic_savez(folder / "trajectories.npz", **arrays)
    atomic_write_text(folder / "metrics.csv", tables.csv_text(rows))
    atomic_write_text(folder / "metrics.tex", tables.latex(
        mean_std_rows(rows, METRICS, spec),
        provenance={"study": f"{name} ({spec.name}), mean ± std over {seeds} seed(s)", **tables.provenance()}))
    summary = {"study": name, "spec": spec.name, "seeds": seeds, "steps": K, "settings": s.__dict__,
               "overrides": list(overrides),
               "optuna": tuned, "optuna_available": tuning.available(),
               "noisy_gap_gbp_vs_lqr": float(np.abs(first["gbp"].u - first["lqr"].u).max())}
    if equivalence is not None:
        summary["equivalence_noise_free"] = equivalence()
        atomic_write_text(folder / "equivalence.json", json.dumps(summary["equivalence_noise_free"], indent=2))
    gbp_team = next(r for r in team if r["controller"] == "gbp")
    summary["gbp_min_distance"] = gbp_team["min_distance_worst"]  # the worst seed's closest approach
    summary["gbp_min_distance_mean"] = gbp_team["min_distance"]
    summary["gbp_time_below_r_star"] = gbp_team["time_below_r_star_worst"]  # the worst seed's
    summary["gbp_time_below_r_star_mean"] = gbp_team["time_below_r_star"]
    summary["two_radii"] = 2 * spec.weights.robot_radius
    summary["r_star"] = spec.weights.safety_radius
    from unigbp_bench.studies.figures import figure_stems, study_figures

    if figures is None:
        figs = study_figures(spec, arrays, folder, list(controllers))
    else:
        figures.append((spec, arrays, folder, list(controllers)))
        figs = [folder / f"{stem}.png" for stem in figure_stems(spec, arrays, list(controllers))]
    atomic_write_text(folder / "metrics_team.csv", tables.csv_text(team))
    atomic_write_text(folder / "metrics.md", _metrics_md(name, cfg, spec, rows, team, summary, figs))
    return summary


def _cell(v: float, std: float, digits: int, near=()) -> str:
    """``"mean ± std"``, or ``n/a`` for a metric that does not apply (NaN)."""
    if not np.isfinite(v):
        return "n/a"
    return f"{tables.fmt(v, digits, near)} ± {tables.fmt(std, 2)}"


def mean_std_rows(rows: list[dict], keys, spec: Spec) -> list[dict]:
    """Rows of "mean ± std" cells for ``keys``; a minimum distance keeps the digits that tell it from
    r* and from 2 x robot radius (:func:`unigbp_bench.tables.fmt`)."""
    near = {"min_distance": (spec.weights.safety_radius, 2 * spec.weights.robot_radius)}
    return [{**{k: r[k] for k in ("controller", "robot") if k in r},
             **{k: _cell(r[k], r[k + "_std"], 4, near.get(k, ())) for k in keys}} for r in rows]


def _metrics_md(name, cfg, spec, rows, team, summary, figs) -> str:
    s = cfg["settings"]
    gs = s.gbp_settings(spec)
    budget = (f"converged each step (tol {gs.tol:g}, {gs.schedule} schedule)" if s.iters is None
              else f"{s.iters} {gs.schedule} iterations per half step")
    if s.carry == "belief":
        budget += ("; **ablation**: each window's start prior is the previous window's belief of x_1 "
                   "(`carry=\"belief\"`), which counts the control costs again in every window")

    def table(keys):
        return tables.markdown(mean_std_rows(rows, keys, spec))
    md = [f"# {cfg['title']}", "",
          f"Spec `{spec.name}`, {summary['steps']} control steps of {spec.dt:g} s, {summary['seeds']} seed(s) "
          f"(mean ± std). GBP: {s.policy} window N = {s.window}, {budget}. Classical: filterpy KF, then "
          "`lqr` (finite-horizon tracking LQR over the same window) or `dlqr` (python-control gain with "
          "reference feed-forward)." + (" Modular: a GTSAM planner on the planning part of the same spec "
                                        "(reference priors, goals, collision factors, no sensing; same receding "
                                        "window, from the KF estimate), then the finite-horizon tracking LQR on "
                                        "the plan." if MODULAR in cfg["controllers"] else "")
          + " Same noise draws for every controller.", "",
          "The team, per controller (mean ± std over the seeds; worst seed: the smallest distance, the longest "
          "time):", "", tables.markdown(team_table(team, spec)), "",
          "Tracking, effort and estimation, per robot:", "",
          table([k for k in TRACKING_METRICS if k not in TEAM_METRICS]), "",
          "Planning, per robot (error to own plan: to the state it planned one step earlier; collisions: "
          "times it came closer than 2 x robot radius to another robot; arrival: staying within "
          f"{ARRIVAL_TOL:g} m of the reference's resting end point, n/a when it has none or never arrives):", "",
          table([k for k in METRICS if k not in TRACKING_METRICS and (k not in TEAM_METRICS or spec.n_robots > 2)]),
          "", "Tables: [metrics.csv](metrics.csv) (per robot, every digit, the keys as written here in snake_case), "
          "[metrics_team.csv](metrics_team.csv), [metrics.tex](metrics.tex) (booktabs).", ""]
    if name == "exp1":
        paper = [{"controller": f"{c} (paper's Table I)", **v} for c, v in PAPER_TABLE_I.items()]
        md += ["The paper's Table I, as printed (its metrics are not defined and its public code computes none "
               "of them; ours are docs/model.md#7-metrics, per robot):", "", tables.markdown(paper), ""]
        eq = summary["equivalence_noise_free"]
        md += ["**T2 in closed loop.** Noise-free sensing: max |u_GBP - u_LQR| over the whole run, per "
               "GBP iteration budget (per half step) and schedule:", "",
               tables.markdown([{"schedule/budget": k, "max abs du (m/s^2)": v} for k, v in eq.items()], digits=3),
               f"With the spec's noise the converged gap is {summary['noisy_gap_gbp_vs_lqr']:.3g} m/s^2: T4's "
               "(the joint window lets the tracking costs pull the state estimate; the KF does not).", ""]
        if summary["optuna"]:
            t = summary["optuna"]
            md += [f"**dlqr-optuna**: the dlqr stack with Q x {t['q_scale']:.3g} and R x {t['r_scale']:.3g}, tuned by "
                   f"Optuna ({t['trials']} trials, TPE, {t['objective']} {t['seed']}: {t['rmse_untuned']:.4g} -> "
                   f"{t['rmse_tuned']:.4g}). The paper's objective and search space are not published.", ""]
        elif not summary["optuna_available"]:
            md += ["(The Optuna-tuned LQR row needs the optional extra: `pip install \".[tune]\"`.)", ""]
    if spec.n_robots > 1:
        md += [gbp_safety_line(summary, spec.weights.safety_radius) + ".", ""]
        if summary["gbp_min_distance"] < summary["two_radii"]:
            why = "" if spec.collisions else " (this spec has no collision factors: nothing tells them apart)"
            md += [f"**The GBP robots collide in this run{why}.**", ""]
    md += [f"![{f.stem}]({f.name})" for f in figs]
    sets = {"--set": " ".join(summary["overrides"])} if summary["overrides"] else {}
    md += ["", tables.provenance_markdown({**tables.provenance(), **sets})]
    return "\n".join(md) + "\n"


def team_table(team: list[dict], spec: Spec) -> list[dict]:
    """The team rows as Markdown/LaTeX cells (mean ± std, the worst seed beside)."""
    near = (spec.weights.safety_radius, 2 * spec.weights.robot_radius)
    out = []
    for r in team:
        row = {"controller": r["controller"]}
        if spec.n_robots > 1:
            row["min_distance"] = _cell(r["min_distance"], r["min_distance_std"], 4, near)
            row["min_distance_worst"] = tables.fmt(r["min_distance_worst"], 4, near)
            row["time_below_r_star"] = _cell(r["time_below_r_star"], r["time_below_r_star_std"], 2)
            row["time_below_r_star_worst"] = tables.fmt(r["time_below_r_star_worst"], 2, [0.0])
        row["seconds_per_step"] = _cell(r["seconds_per_step"], r["seconds_per_step_std"], 3)
        row["iterations_per_step"] = _cell(r["iterations_per_step"], r["iterations_per_step_std"], 3)
        out.append(row)
    return out


def gbp_safety_line(summary: dict, r_star: float) -> str:
    """GBP's closest approach and time inside r* over the seeds, each as mean and worst seed."""
    near = (r_star, summary["two_radii"])
    d_mean, d_worst = (tables.fmt(summary[k], 4, near) for k in ("gbp_min_distance_mean", "gbp_min_distance"))
    t_mean, t_worst = (tables.fmt(summary[k], 2, [0.0]) for k in ("gbp_time_below_r_star_mean",
                                                                  "gbp_time_below_r_star"))
    return (f"GBP closest approach over {summary['seeds']} seed(s): mean {d_mean} m, worst seed {d_worst} m "
            f"(2 x robot radius {summary['two_radii']:g} m, r* = {r_star:g} m); time inside r*: mean {t_mean} s, "
            f"worst seed {t_worst} s")


def run_studies(names, out: Path, seeds: int = 1, progress: bool = True, duration: float | None = None,
                **options) -> int:
    """Run several studies (shipped names or spec paths); print where each wrote its tables.

    Every spec is read first, so that a bad one is refused before any study runs; their runs go to the
    executor as one batch (:func:`run_study_batch`, whose keywords ``options`` are: overrides, executor,
    jobs, scheduler, carry)."""
    for n in names:
        study_config(n, options.get("overrides", ()))
    summaries = run_study_batch(names, out, seeds, progress, duration, **options)
    for sm in summaries:
        print(printable(f"{sm['study']}: wrote {Path(out) / sm['study']}/metrics.md"))
    return 0
