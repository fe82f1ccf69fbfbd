"""The main job: every shipped spec solved by GBP and by GTSAM, compared, in DIR/REPORT.md."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unigbp_bench import api, tables
from unigbp_bench.cache import MISSING, cache_key, entry_path, load, write_entry
from unigbp_bench.executor import run_tasks
from unigbp_bench.io import atomic_write_text, printable
from unigbp_bench.solvers.kernels import compile_chain_kernels, compile_kernels
from unigbp_bench.spec import load_spec
from unigbp_bench.studies import shipped_specs
from unigbp_bench.studies.figures import solution_figure, study_figures, study_figures_current


def compare(spec) -> tuple[dict, object, object]:
    """Solve one spec with GTSAM and GBP; the comparison row and both solutions."""
    graph = api.as_graph(spec)
    tree = graph.is_tree()
    ref = api.solve(graph, solver="gtsam", spec=spec, covariances=tree)
    gbp = api.solve(graph, solver="gbp", spec=spec, covariances=tree)
    xr, xg = ref.trajectories(), gbp.trajectories()
    dx = np.abs(xr["x"] - xg["x"])
    row = {
        "spec": spec.name, "mode": spec.mode, "robots": spec.n_robots, "factors": graph.n_factors,
        "collisions": spec.collisions, "gbp_schedule": gbp.solver.removeprefix("gbp-"),
        "gbp_iterations": gbp.iterations, "gbp_converged": gbp.converged,
        "max_dev_x": float(np.max(dx)),
        "max_dev_position": float(np.max(dx[..., :min(2, spec.n)])),
        "max_dev_velocity": float(np.max(dx[..., 2:4])) if spec.n == 4 else float("nan"),
        "max_dev_u": float(np.max(np.abs(xr["u"] - xg["u"]))),
        "max_dev_cov_x": float(np.max(np.abs(xr["cov_x"] - xg["cov_x"]))) if tree else "n/a (loopy)",
        "min_distance_gbp": gbp.min_distance(), "min_distance_gtsam": ref.min_distance(),
        "gbp_seconds": gbp.seconds, "gtsam_seconds": ref.seconds,
        "energy_gbp": graph.energy(gbp.values), "energy_gtsam": graph.energy(ref.values),
        "minimum": api.compare_minima(gbp, ref)[1],
    }
    return row, gbp, ref


#: the report's two tables (Markdown and LaTeX; ``solve.csv`` has every key): what was solved, and how
#: far GBP is from GTSAM
SOLVED = ("spec", "mode", "robots", "factors", "collisions", "gbp_schedule", "gbp_iterations", "gbp_converged",
          "gbp_seconds", "gtsam_seconds")
AGREEMENT = ("spec", "max_dev_position", "max_dev_velocity", "max_dev_u", "max_dev_cov_x", "min_distance_gbp",
             "min_distance_gtsam", "energy_gbp", "energy_gtsam", "minimum")
TABLE_NOTES = (
    "Every shipped spec compiled once into the graph IR and solved by the in-house GBP engine and by GTSAM "
    "(exact sparse solve; Gauss-Newton with line search when there are collision factors).",
    "Δ is GBP minus GTSAM, the largest absolute difference over all robots and steps: p position, v velocity, "
    "u input, Σx the state covariance (entries in the state's units squared), compared where the graph is a "
    "tree (on loopy graphs GBP is exact in the means only).",
    "The energy is the graph's negative log-density at the answer, E = ½ Σ ρᵀ W ρ over every factor "
    "(dimensionless). With collision factors it is not convex: \"same minimum\" says whether GBP and GTSAM "
    "reached the same local minimum (else the lower energy is the better answer; neither is proven global).",
)


def _compare_entry(name: str, path: Path, out: Path):
    """(spec, figure, cache entry, key) of one shipped spec's row."""
    spec = load_spec(path)
    key = cache_key("report-compare", {"spec": spec.fingerprint()})
    return spec, out / f"{name}_trajectories.png", entry_path(out / ".cache", f"compare-{name}", key), key


def stored_compare(name: str, path: Path, out: Path):
    """The row :func:`compare_spec` stored for the same spec with this code (and its figure), or MISSING."""
    return _stored_row(*_compare_entry(name, path, out)[1:])


def _stored_row(fig: Path, entry: Path, key: str):
    return load(entry, key) if fig.exists() else MISSING


def compare_spec(name: str, path: Path, out: Path) -> dict:
    """The report's row of one shipped spec, with its figure ``out/<name>_trajectories.png``: solved by
    :func:`compare`, or read from the cache when the same spec was solved before (a resumed report)."""
    spec, fig, entry, key = _compare_entry(name, path, out)
    row = _stored_row(fig, entry, key)
    if row is MISSING:
        row, gbp, ref = compare(spec)
        solution_figure(gbp, fig, overlay=ref)
        write_entry(entry, key, row, {"what": "report-compare", "spec": name})
    return row


def report_task(kind: str, *args):
    """One task of the report's tail: ``("figures", spec, arrays, folder, controllers)`` draws a study's
    figures (:func:`~unigbp_bench.studies.figures.study_figures`), ``("verify-figures", claims, out)``
    verify's (:func:`~unigbp_bench.studies.verify.outputs.draw_figures`), ``("compare", name, path, out)``
    solves a shipped spec (:func:`compare_spec`)."""
    from unigbp_bench.studies.verify.outputs import draw_figures

    tasks = {"figures": study_figures, "verify-figures": draw_figures, "compare": compare_spec}
    return tasks[kind](*args)


def _columns(rows: list[dict], keys) -> list[dict]:
    return [{k: r[k] for k in keys if k in r} for r in rows]


def _radii(spec) -> tuple[float, float]:
    """The distances a minimum distance is compared with: r* and 2 x robot radius (m)."""
    return spec.weights.safety_radius, 2 * spec.weights.robot_radius


def run_report(out: Path, seeds: int = 2, **executor_options) -> int:
    """Write ``out/REPORT.md``: every shipped spec solved by both backends (``solve.csv``, one figure
    per spec), the theorem study (``verify.md``, ``verify.json``) and the three studies. 0 when
    everything is ok.

    ``executor_options`` (``executor``, ``jobs``, ``scheduler`` of :func:`unigbp_bench.executor.run_tasks`;
    by default a local pool of every core) run the verify stages and each study's (seed, controller) runs
    as parallel tasks; every task is seeded, so the tables are those of a serial run but for wall times.
    """
    from unigbp_bench.studies.experiments import STUDIES, STUDY_SEEDS, gbp_safety_line, run_study_batch
    from unigbp_bench.studies.verify import cached_claims, claim_rows, write_outputs
    from unigbp_bench.studies.verify.outputs import figures_current

    claims = cached_claims(out, seeds, **executor_options)
    write_outputs(claims, out, figures=False)  # its figures are drawn with the tail's tasks
    drawing = []  # the studies' figures, drawn with the shipped specs' comparisons as parallel tasks
    studies = run_study_batch(list(STUDIES), out, seeds=STUDY_SEEDS, figures=drawing, **executor_options)
    specs = shipped_specs()
    stored = [stored_compare(name, path, out) for name, path in specs.items()]
    # what a rerun finds done is not handed to the executor (no pool for a rerun)
    tasks = [("figures", *job) for job in drawing if not study_figures_current(*job)] + \
        ([] if figures_current(claims, out) else [("verify-figures", claims, out)]) + \
        [("compare", name, path, out) for (name, path), row in zip(specs.items(), stored, strict=True)
         if row is MISSING]
    outcomes = run_tasks(report_task, tasks, retries=0, desc="report", setup=compile_kernels,
                         warm=compile_chain_kernels, **executor_options) if tasks else []
    for task, o in zip(tasks, outcomes, strict=True):
        if not o.ok:
            where = task[1] if task[0] == "compare" else task[3] if task[0] == "figures" else out  # spec or folder
            raise RuntimeError(f"report: {task[0]} {where}: {o.error}")
    solved = iter(o.value for task, o in zip(tasks, outcomes, strict=True) if task[0] == "compare")
    rows = [next(solved) if row is MISSING else row for row in stored]
    figs = [(name, out / f"{name}_trajectories.png") for name in specs]
    radii = {r for path in specs.values() for r in _radii(load_spec(path))}
    atomic_write_text(out / "solve.csv", tables.csv_text(rows))
    radii = sorted(radii)
    near = {"min_distance_gbp": radii, "min_distance_gtsam": radii}
    prov = tables.provenance()
    solved, agreement = _columns(rows, SOLVED), _columns(rows, AGREEMENT)
    atomic_write_text(out / "solve.tex", "\n".join(
        [tables.latex(solved, thresholds=near, provenance=prov), tables.latex(agreement, thresholds=near)]))
    md = ["# unigbp_bench report", "", *TABLE_NOTES, "", "### What was solved", "",
          tables.markdown(solved, thresholds=near), "### GBP against GTSAM", "",
          tables.markdown(agreement, thresholds=near),
          "Tables: [solve.csv](solve.csv) (every column), [solve.tex](solve.tex) (the two tables)", ""]
    for name, fig in figs:
        md += [f"## {name}", "", f"![{name}]({fig.name})", ""]
    md += ["## Theorem 1, claim by claim", "", tables.markdown(claim_rows(claims), digits=3),
           "The walkthrough, with figures: [verify.md](verify.md); every number: [verify.json](verify.json).", ""]
    md += ["## The paper's experiments in closed loop", ""]
    for sm in studies:
        title = STUDIES[sm["study"]]["title"]
        md.append(f"- [{title}]({sm['study']}/metrics.md): {gbp_safety_line(sm, sm['r_star'])}.")
    if "equivalence_noise_free" in studies[0]:
        eq = studies[0]["equivalence_noise_free"]
        md.append(f"- T2 in closed loop (exp1, noise-free): max abs du GBP vs LQR = {eq['sweep/converged']:.2g} "
                  f"converged, {eq['flood/2']:.3g} with 2 flood iterations per half step (the paper's budget).")
    md += ["", tables.provenance_markdown(prov)]
    atomic_write_text(out / "REPORT.md", "\n".join(md))
    print(tables.markdown(solved, thresholds=near))
    print(tables.markdown(agreement, thresholds=near))
    print(tables.markdown(claim_rows(claims), digits=3))
    print(printable(f"wrote {out / 'REPORT.md'}"))
    ok = all(r["gbp_converged"] for r in rows) and all(c.ok for c in claims)
    return 0 if ok else 1
