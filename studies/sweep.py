"""``unigbp-bench sweep``: a spec over a Cartesian grid of ``--set`` overrides x seeds, as independent tasks.

Every (grid point, seed) is one task, keyed by a content hash (:func:`unigbp_bench.cache.cache_key` of
the overridden spec's fingerprint, the seed, what is run and the package source). A task writes its
metrics atomically to ``DIR/tasks/<key>.json`` as it finishes, so a rerun, or a sweep whose workers
were killed, runs only the tasks without a valid entry. A task that raises is retried, then reported
in the table (column ``failed`` and the list under it), never dropped.

What a task runs (``--what``):

* ``solve`` (default): the planning window by GTSAM and by GBP (as ``report`` does): the GBP iterations
  and convergence, the largest deviations from GTSAM, minimum distances and seconds. The solve is
  deterministic: the seeds repeat it, so the spread is that of the wall times;
* ``study``: the closed loop of each controller (gbp, lqr, dlqr) with the seed's noise draws; the
  metrics of ``study`` per controller, averaged over the robots (``min_distance``: the smallest,
  ``time_below_r_star``: the largest).

Outputs in ``DIR``: ``sweep.csv`` (mean and std columns, full precision), ``sweep.md``, ``sweep.tex``
(booktabs; mean ± std over the seeds that finished) and ``sweep_<key>.png`` per swept key.
"""

from __future__ import annotations

import itertools
import math
from dataclasses import dataclass
from pathlib import Path

import numpy as np

from unigbp_bench import tables
from unigbp_bench.cache import MISSING, cache_key, load, write_entry
from unigbp_bench.executor import run_tasks
from unigbp_bench.io import atomic_savefig, atomic_write_text, ensure_writable, printable
from unigbp_bench.limits import LimitError, check_solve, check_study, check_sweep_size, default_budget
from unigbp_bench.solvers.kernels import compile_chain_kernels, compile_kernels
from unigbp_bench.spec import Spec, SpecError, load_spec, parse_override
from unigbp_bench.spec.files import key_covers
from unigbp_bench.spec.overrides import scan

WHAT = ("solve", "study")
STUDY_CONTROLLERS = ("gbp", "lqr", "dlqr")


@dataclass(frozen=True)
class Task:
    """One (grid point, seed): ``point`` is ((key, value text), ...), ``spec`` the validated spec with
    its overrides (sent to the worker as it is: no worker reads a file), ``entry`` the result file."""

    point: tuple[tuple[str, str], ...]
    seed: int
    overrides: tuple[str, ...]
    spec: Spec
    key: str
    entry: Path
    settings: object = None  # --what study: the closed-loop LoopSettings, the same as `study` on this spec

    def producer(self, what: str, spec_arg) -> dict:
        """What an entry says produced it."""
        return {"what": f"sweep-{what}", "spec": str(spec_arg), "overrides": list(self.overrides), "seed": self.seed}


def split_values(text: str) -> list[str]:
    """``"1e-3,[0,1],'a,b'"`` -> ``["1e-3", "[0,1]", "'a,b'"]``: commas outside brackets and quotes."""
    out, cur = [], []
    for ch, depth, quoted in scan(text):
        if ch == "," and depth == 0 and not quoted:
            out.append("".join(cur).strip())
            cur = []
            continue
        cur.append(ch)
    out.append("".join(cur).strip())
    return out


def overlap(a: str, b: str) -> bool:
    """Whether spec keys ``a`` and ``b`` set the same value: equal, or one a table above the other
    (``time`` and ``time.horizon``; ``robots`` and ``robots[0].start``)."""
    return key_covers(a, b) or key_covers(b, a)


def parse_grid(texts) -> list[tuple[str, list[str]]]:
    """``["weights.sigma_dynamics=1e-3,1e-2"]`` -> ``[("weights.sigma_dynamics", ["1e-3", "1e-2"])]``.

    Raises
    ------
    SpecError
        A malformed ``--grid``, an empty value or a key given twice (one line naming it).
    """
    grid: list[tuple[str, list[str]]] = []
    for text in texts:
        key, sep, values = text.partition("=")
        key = key.strip()
        if not sep or not key:
            raise SpecError("--grid", key or text, f"expected KEY=V1,V2,..., got {text!r}")
        vals = split_values(values)
        if any(not v for v in vals):
            raise SpecError("--grid", key, f"an empty value in {values!r}")
        if key in (k for k, _ in grid):
            raise SpecError("--grid", key, "given twice")
        for other, _ in grid:
            if overlap(key, other):
                raise SpecError("--grid", key, f"overlaps --grid {other}: sweep one of them (each point would set "
                                "the same spec key twice)")
        repeated = sorted({v for v in vals if vals.count(v) > 1})
        if repeated:
            raise SpecError("--grid", key, f"value {repeated[0]} given twice")
        for v in vals:
            parse_override(f"{key}={v}")
        grid.append((key, vals))
    if not grid:
        raise SpecError("--grid", "", "give at least one --grid KEY=V1,V2,...")
    return grid


def study_settings(spec_arg: str, overrides=()):
    """The closed-loop settings ``study`` runs ``spec_arg`` with (with these overrides): a shipped study's
    own, else those of a spec file (receding window N = min(time.horizon, 50))."""
    from unigbp_bench.studies.experiments import study_config

    return study_config(spec_arg, overrides)[1]["settings"]


def _shipped_study(spec_arg: str) -> bool:
    from unigbp_bench.studies.experiments import STUDIES

    return str(spec_arg) in STUDIES


def _grid_error(e: SpecError, sets) -> SpecError:
    """A spec error of a grid point: blamed on ``--grid`` when no ``--set`` of the user gave the key."""
    if e.source.startswith("--set ") and e.source[len("--set "):] not in tuple(sets):
        return SpecError(f"--grid {e.source[len('--set '):]}", e.key, e.message)
    return e


def plan(spec_arg: str, grid, seeds: int, what: str, sets=(), out: Path = Path(".")) -> list[Task]:
    """Every task of the sweep, each grid point validated by the spec loader before anything runs.

    Raises
    ------
    SpecError
        When a grid point gives an invalid spec (the loader's one-line message).
    """
    import dataclasses

    if what not in WHAT:
        raise SpecError("--what", "", f"must be one of {', '.join(WHAT)}, got {what!r}")
    keys = [k for k, _ in grid]
    for text in sets:
        set_key = text.partition("=")[0].strip()
        for k in keys:
            if overlap(set_key, k):
                raise SpecError("--set", set_key, f"overlaps --grid {k}: the grid would override it")
    if what == "study" and _shipped_study(spec_arg):
        for k in keys:
            if overlap(k, "time.horizon"):
                raise SpecError("--grid", k, f"study {spec_arg} runs its own receding window "
                                f"(N = {study_settings(spec_arg).window}), whatever time.horizon says: every point "
                                "would run the same; to vary the window, sweep a spec file (./my.toml)")
    tasks, seen = [], {}
    for values in itertools.product(*(v for _, v in grid)):
        overrides = tuple(sets) + tuple(f"{k}={v}" for k, v in zip(keys, values, strict=True))
        try:
            spec = load_spec(spec_arg, overrides)
        except SpecError as e:
            raise _grid_error(e, sets) from None
        loop = study_settings(spec_arg, overrides) if what == "study" else None
        settings = dataclasses.asdict(loop) if loop is not None else None
        point = ", ".join(f"{k}={v}" for k, v in zip(keys, values, strict=True))
        if spec.fingerprint() in seen:
            raise SpecError("--grid", keys[0], f"the points {seen[spec.fingerprint()]} and {point} give the same "
                            "spec: sweep values that differ")
        seen[spec.fingerprint()] = point
        for seed in range(seeds):
            key = cache_key(f"sweep-{what}", {"spec": spec.fingerprint(), "seed": seed, "settings": settings})
            tasks.append(Task(tuple(zip(keys, values, strict=True)), seed, overrides, spec, key,
                              Path(out) / "tasks" / f"{key}.json", loop))
    return tasks


# --------------------------------------------------------------------------------------------
# one task
# --------------------------------------------------------------------------------------------


def solve_metrics(spec: Spec, seed: int) -> dict:
    """``report.compare`` of the spec (GTSAM and GBP), its numeric fields; ``seed`` only repeats it."""
    from unigbp_bench.studies.report import compare

    row, _, _ = compare(spec)
    return {k: float(v) for k, v in row.items() if isinstance(v, int | float) and k not in ("robots", "collisions")}


def study_metrics(spec: Spec, seed: int, settings) -> dict:
    """Each controller in closed loop with noise seed ``seed``: ``<controller>_<metric>`` over the robots."""
    from unigbp_bench.control import n_steps, references, run_controller
    from unigbp_bench.studies.metrics import METRICS, metrics

    ref = references(spec, n_steps(spec))
    out = {}
    for c in STUDY_CONTROLLERS:
        per_robot = metrics(run_controller(spec, c, settings, seed), spec, ref)
        for m in METRICS:
            vals = [r[m] for r in per_robot]
            agg = min if m == "min_distance" else max if m == "time_below_r_star" else np.mean
            out[f"{c}_{m}"] = float(agg(vals))
    return out


def run_task(spec: Spec, seed: int, what: str, settings, entry: str, key: str, producer: dict) -> dict:
    """Compute one task's metrics and write them to ``entry`` (atomically) before returning them.

    ``settings``: the closed-loop :class:`LoopSettings` of ``what == "study"``. A worker that cannot
    write ``entry`` (a cluster node without the client's file system) only returns them: the client
    writes every result as it arrives.
    """
    if what == "solve":
        values = solve_metrics(spec, seed)
    else:
        values = study_metrics(spec, seed, settings)
    try:
        write_entry(entry, key, values, producer)
    except OSError:
        pass
    return values


# --------------------------------------------------------------------------------------------
# the sweep
# --------------------------------------------------------------------------------------------


def run_sweep(spec_arg: str, grid_texts, out: Path, seeds: int = 1, what: str = "solve", sets=(),
              executor: str = "local", jobs: int | None = None, scheduler: str | None = None, retries: int = 1,
              progress: bool = True) -> int:
    """Plan, skip what finished before, run the rest, write the tables and figures.

    Returns
    -------
    int
        0 when every task finished, 1 when some failed after their retries (they are in the table).
    """
    grid = parse_grid(grid_texts)
    check_sweep_size(math.prod(len(v) for _, v in grid), seeds)
    tasks = plan(spec_arg, grid, seeds, what, sets, out)
    check_tasks(tasks, what, jobs)
    ensure_writable(Path(out) / "tasks")  # a read-only tasks/ is found now, not after the work
    results: dict[int, dict] = {}
    for i, t in enumerate(tasks):
        value = load(t.entry, t.key)
        if value is not MISSING:
            results[i] = value
    todo = [i for i in range(len(tasks)) if i not in results]
    print(f"sweep: {len(tasks)} tasks ({len(tasks) // seeds} grid points x {seeds} seeds), "
          f"{len(results)} finished before, running {len(todo)} ({executor})")
    errors: dict[int, str] = {}
    if todo:
        outcomes = run_tasks(run_task, [(tasks[i].spec, tasks[i].seed, what, tasks[i].settings, str(tasks[i].entry),
                                         tasks[i].key, tasks[i].producer(what, spec_arg)) for i in todo],
                             executor=executor, jobs=jobs, scheduler=scheduler, retries=retries, desc="sweep",
                             progress=progress, setup=compile_kernels,
                             warm=compile_chain_kernels)
        for i, o in zip(todo, outcomes, strict=True):
            if o.ok:
                results[i] = o.value
                if not tasks[i].entry.exists():  # written by a worker on another file system
                    write_entry(tasks[i].entry, tasks[i].key, o.value, tasks[i].producer(what, spec_arg))
            else:
                errors[i] = f"{o.error} (after {o.attempts} attempts)"
    rows = aggregate(tasks, results, errors)
    write_outputs(rows, tasks, errors, grid, Path(out), spec_arg, what)
    print(tables.markdown(_display(rows)))
    for i, e in errors.items():
        print(printable(f"failed: {_label(tasks[i])}: {e}"))
    print(printable(f"wrote {Path(out) / 'sweep.md'}, sweep.csv, sweep.tex and {len(grid)} figure(s)"))
    return 1 if errors else 0


def check_tasks(tasks: list[Task], what: str, jobs: int | None) -> None:
    """:mod:`unigbp_bench.limits` on every distinct spec of the sweep, before the first task starts: the
    memory budget is shared by the workers that solve at once.

    Raises
    ------
    LimitError
        The first spec that would not fit (one line, the loader's source and the limit).
    """
    from unigbp_bench.executor import default_jobs

    workers = max(1, min(default_jobs() if jobs is None else jobs, len(tasks)))
    budget = default_budget() // workers
    checked = set()
    for t in tasks:
        if t.spec.fingerprint() in checked:
            continue
        checked.add(t.spec.fingerprint())
        try:
            if what == "solve":  # report.compare: GTSAM with marginals, then GBP
                check_solve(t.spec, "gtsam", covariances=True, budget=budget)
                check_solve(t.spec, "gbp", covariances=True, budget=budget)
            else:
                check_study(t.spec, t.settings, jobs=workers, budget=budget * workers)
        except LimitError as e:
            point = ", ".join(f"{k}={v}" for k, v in t.point)
            shared = f", the memory shared by {workers} workers at once" if workers > 1 else ""
            raise LimitError(f"{e} (--grid point {point}{shared})") from None


def _label(t: Task) -> str:
    return ", ".join(f"{k}={v}" for k, v in t.point) + f", seed {t.seed}"


def aggregate(tasks: list[Task], results: dict[int, dict], errors: dict[int, str]) -> list[dict]:
    """One row per grid point: the point, seeds finished, seeds failed, then mean and std of every metric."""
    points: dict[tuple, list[int]] = {}
    for i, t in enumerate(tasks):
        points.setdefault(t.point, []).append(i)
    names = list(dict.fromkeys(m for r in results.values() for m in r))
    rows = []
    for point, idx in points.items():
        done = [results[i] for i in idx if i in results]
        row = {k: v for k, v in point}
        row["seeds"] = len(done)
        row["failed"] = sum(i in errors for i in idx)
        for m in names:
            vals = np.array([r[m] for r in done if m in r], dtype=float)
            row[m] = float(vals.mean()) if vals.size else math.nan
            row[f"{m}_std"] = float(vals.std()) if vals.size else math.nan
        rows.append(row)
    return rows


def _display(rows: list[dict]) -> list[dict]:
    """The rows with "mean ± std" cells (the tables of sweep.md and sweep.tex)."""
    out = []
    for r in rows:
        d = {}
        for k, v in r.items():
            if k.endswith("_std") and k.removesuffix("_std") in r:  # shown beside its mean
                continue
            std = r.get(f"{k}_std")
            d[k] = v if std is None else f"{v:.4g} ± {std:.2g}"
        out.append(d)
    return out


def write_outputs(rows, tasks, errors, grid, out: Path, spec_arg, what) -> None:
    """``sweep.csv``, ``sweep.md``, ``sweep.tex`` and a figure per swept key."""
    shown = _display(rows)
    atomic_write_text(out / "sweep.csv", tables.csv_text(rows))
    tex = tables.latex(shown).replace("±", r"$\pm$")
    atomic_write_text(out / "sweep.tex", "% needs \\usepackage{booktabs}; mean $\\pm$ std over seeds\n" + tex)
    figs = [sweep_figure(rows, grid, key, out / f"sweep_{_slug(key)}.png", what) for key, _ in grid]
    seeds = len({t.seed for t in tasks})
    md = [f"# Sweep of `{spec_arg}` ({what})", "",
          f"{len(tasks)} tasks: {len(rows)} grid points x {seeds} seed(s); cells are mean ± std over the seeds "
          "that finished (`seeds`), `failed` counts the seeds that raised after their retries.", "",
          tables.markdown(shown), "Tables: [sweep.csv](sweep.csv), [sweep.tex](sweep.tex)", ""]
    if errors:
        md += ["## Failed tasks", ""] + [f"- {_label(tasks[i])}: {e}" for i, e in errors.items()] + [""]
    md += [f"![{f.stem}]({f.name})" for f in figs]
    atomic_write_text(out / "sweep.md", "\n".join(md) + "\n")


def _slug(key: str) -> str:
    return "".join(ch if ch.isalnum() or ch in "._-" else "_" for ch in key)


def _panels(rows: list[dict], what: str) -> dict[str, list[tuple[str, str]]]:
    """Metric -> [(column, line label)]: a study's controllers share the panel of their metric."""
    skip = {"seeds", "failed"}
    cols = [k for k in rows[0] if f"{k}_std" in rows[0] and k not in skip]
    panels: dict[str, list[tuple[str, str]]] = {}
    for c in cols:
        ctrl, _, metric = c.partition("_")
        if what == "study" and ctrl in STUDY_CONTROLLERS:
            panels.setdefault(metric, []).append((c, ctrl))
        else:
            panels.setdefault(c, []).append((c, ""))
    return panels


def _number(key: str, text: str):
    value = parse_override(f"{key}={text}")[1]
    return float(value) if isinstance(value, int | float) and not isinstance(value, bool) else None


def sweep_figure(rows: list[dict], grid, key: str, path: Path, what: str) -> Path:
    """Every metric against the swept ``key`` (mean with std error bars), one line per value of the other
    swept keys (and per controller for a study); a log axis where the values span a decade or more."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    values = dict(grid)[key]
    nums = [_number(key, v) for v in values]
    numeric = all(x is not None for x in nums)
    xpos = dict(zip(values, nums if numeric else range(len(values)), strict=True))
    others = [k for k, _ in grid if k != key]
    panels = _panels(rows, what) if rows else {}
    ncol = min(4, max(1, len(panels)))
    nrow = max(1, math.ceil(len(panels) / ncol))
    fig, axes = plt.subplots(nrow, ncol, figsize=(3.6 * ncol, 2.8 * nrow), squeeze=False)
    for ax, (metric, series) in zip(axes.flat, panels.items(), strict=False):
        for col, label in series:
            groups: dict[tuple, list[dict]] = {}
            for r in rows:
                groups.setdefault(tuple(r[k] for k in others), []).append(r)
            for rest, rs in groups.items():
                name = ", ".join([label] * bool(label) + [f"{k}={v}" for k, v in zip(others, rest, strict=True)])
                x = [xpos[r[key]] for r in rs]
                ax.errorbar(x, [r[col] for r in rs], yerr=[r[f"{col}_std"] for r in rs], marker="o", ms=3,
                            capsize=2, label=name or None)
        if numeric and min(nums) > 0 and max(nums) >= 10 * min(nums):
            ax.set_xscale("log")
        ys = np.array([r[c] for r in rows for c, _ in series], dtype=float)
        ys = ys[np.isfinite(ys)]
        if ys.size and ys.min() > 0 and ys.max() >= 100 * ys.min():
            ax.set_yscale("log")
        if not numeric:
            ax.set_xticks(range(len(values)), values, rotation=30, fontsize=7)
        ax.set_title(metric, fontsize=9)
        ax.set_xlabel(key, fontsize=8)
        if ax.get_legend_handles_labels()[0]:
            ax.legend(fontsize=6)
    for ax in list(axes.flat)[len(panels):]:
        ax.axis("off")
    fig.suptitle(f"sweep over {key}", fontsize=10)
    fig.tight_layout()
    out = atomic_savefig(fig, path, dpi=100)
    plt.close(fig)
    return out
