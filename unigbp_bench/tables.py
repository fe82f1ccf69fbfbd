"""Tables as Markdown, CSV and LaTeX, from one list of rows (dicts with the same keys).

CSV keeps the keys (snake_case, machine-readable) and full precision. Markdown and LaTeX print a
readable header with the unit for every key :data:`COLUMNS` knows (``min_distance`` ->
"Min. distance (m)"), and never round a number across a threshold it is compared with: give
``thresholds={"min_distance": [1.32, 1.2]}`` and 1.3198 prints as 1.3198, not 1.32 (see :func:`fmt`).
"""

from __future__ import annotations

import csv
import io
import math

#: key -> (readable name, unit or ""), for Markdown and LaTeX headers. A key ending in ``_std`` or a
#: name not listed prints as it is.
COLUMNS: dict[str, tuple[str, str]] = {
    "controller": ("Controller", ""),
    "robot": ("Robot", ""),
    "rmse": ("RMSE", "m"),
    "max_error": ("Max. error", "m"),
    "iae": ("IAE", "m s"),
    "total_effort": ("Total effort", "m/s"),
    "avg_effort": ("Avg. effort", "m/s²"),
    "min_distance": ("Min. distance", "m"),
    "time_below_r_star": ("Time inside r*", "s"),
    "min_distance_worst": ("Min. distance, worst seed", "m"),
    "time_below_r_star_worst": ("Time inside r*, worst seed", "s"),
    "estimate_rmse": ("Estimate RMSE", "m"),
    "velocity_estimate_rmse": ("Velocity estimate RMSE", "m/s"),
    "seconds_per_step": ("Wall time per step", "s"),
    "iterations_per_step": ("Solver iterations per step", ""),
    "plan_rmse": ("Error to own plan", "m"),
    "path_length": ("Path length", "m"),
    "ldlj": ("Log dimensionless jerk", ""),
    "arrival_time": ("Arrival time", "s"),
    "collision_events": ("Collisions (contact events)", ""),
    "collisions": ("Collision factors", ""),
    "spec": ("Spec", ""),
    "mode": ("Mode", ""),
    "robots": ("Robots", ""),
    "factors": ("Factors", ""),
    "gbp_schedule": ("GBP schedule", ""),
    "gbp_iterations": ("GBP iterations", ""),
    "gbp_converged": ("GBP converged", ""),
    "max_dev_x": ("Max. |Δx| GBP vs GTSAM", ""),
    "max_dev_u": ("Max. |Δu|", "m/s²"),
    "max_dev_cov_x": ("Max. |ΔΣx|", ""),
    "max_dev_position": ("Max. |Δp|", "m"),
    "max_dev_velocity": ("Max. |Δv|", "m/s"),
    "energy_gbp": ("Energy GBP", ""),
    "energy_gtsam": ("Energy GTSAM", ""),
    "minimum": ("Same minimum", ""),
    "min_distance_gbp": ("Min. distance GBP", "m"),
    "min_distance_gtsam": ("Min. distance GTSAM", "m"),
    "gbp_seconds": ("GBP time", "s"),
    "gtsam_seconds": ("GTSAM time", "s"),
}


def header(key: str) -> str:
    """The readable column name with its unit, e.g. ``"Min. distance (m)"``; unknown keys as given."""
    name, unit = COLUMNS.get(key, (key, ""))
    return f"{name} ({unit})" if unit else name


def fmt(v, digits: int = 4, thresholds=()) -> str:
    """A cell: floats to ``digits`` significant digits, more where rounding would cross a threshold.

    Parameters
    ----------
    v : object
        The value (bool -> yes/no, float -> %g, anything else -> str).
    digits : int
        Significant digits.
    thresholds : sequence of float
        Values this number is compared with: the printed number is on the same side of (or equal to)
        every threshold as the true one, with up to 17 digits.
    """
    if isinstance(v, bool):
        return "yes" if v else "no"
    if not isinstance(v, float):
        return str(v)
    if not math.isfinite(v):
        return "n/a" if math.isnan(v) else str(v)
    d = digits
    while d < 17:
        text = f"{v:.{d}g}"
        shown = float(text)
        if all((shown > t) == (v > t) and (shown < t) == (v < t) for t in thresholds):
            return text
        d += 1
    return repr(v)


def _cells(rows: list[dict], digits: int, thresholds: dict | None) -> list[list[str]]:
    thresholds = thresholds or {}
    return [[fmt(r[k], digits, thresholds.get(k, ())) for k in rows[0]] for r in rows]


def markdown(rows: list[dict], digits: int = 4, thresholds: dict | None = None) -> str:
    """A GitHub-flavoured Markdown table (readable headers, see :func:`header` and :func:`fmt`)."""
    if not rows:
        return "(no rows)\n"
    keys = list(rows[0])

    def esc(text: str) -> str:  # a "|" inside a cell would end it
        return text.replace("|", "\\|")

    out = ["| " + " | ".join(esc(header(k)) for k in keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    out += ["| " + " | ".join(esc(c) for c in cells) + " |" for cells in _cells(rows, digits, thresholds)]
    return "\n".join(out) + "\n"


def csv_text(rows: list[dict]) -> str:
    """CSV with full precision (repr of floats)."""
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


_LATEX = {"\\": r"\textbackslash{}", "&": r"\&", "%": r"\%", "$": r"\$", "#": r"\#", "_": r"\_",
          "{": r"\{", "}": r"\}", "~": r"\textasciitilde{}", "^": r"\textasciicircum{}",
          "±": r"$\pm$", "²": r"$^2$", "Δ": r"$\Delta$", "Σ": r"$\Sigma$", "|": r"$|$", "*": r"$^*$",
          "<": r"$<$", ">": r"$>$"}


def latex_escape(text: str) -> str:
    """Text safe in a LaTeX tabular cell (plain LaTeX: no package beyond booktabs needed)."""
    return "".join(_LATEX.get(ch, ch) for ch in text)


def latex(rows: list[dict], digits: int = 4, thresholds: dict | None = None, provenance: dict | None = None) -> str:
    """A booktabs LaTeX tabular (readable headers; :func:`fmt` cells), preceded by comment lines
    saying it needs ``\\usepackage{booktabs}`` and, when given, the provenance."""
    if not rows:
        return ""
    keys = list(rows[0])
    numeric = ["r" if all(isinstance(r[k], int | float) and not isinstance(r[k], bool) for r in rows) else "l"
               for k in keys]  # numbers right-aligned, text left
    out = [r"% needs \usepackage{booktabs} in the preamble; plain LaTeX otherwise (no other package)"]
    out += [f"% {k}: {v}" for k, v in (provenance or {}).items()]
    out += [r"\begin{tabular}{" + "".join(numeric) + "}", r"\toprule",
            " & ".join(latex_escape(header(k)) for k in keys) + r" \\", r"\midrule"]
    out += [" & ".join(latex_escape(c) for c in cells) + r" \\" for cells in _cells(rows, digits, thresholds)]
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n"


def provenance() -> dict:
    """Where a table comes from: package version, git commit (of the checkout it runs from, else the one
    it was installed from), the versions
    of numpy, scipy, gtsam, control and filterpy, Python, the machine and the date (UTC)."""
    import datetime
    import os
    import platform
    import subprocess
    from importlib import metadata
    from pathlib import Path

    from unigbp_bench import __version__

    out = {"unigbp_bench": __version__}
    try:
        here = Path(__file__).resolve().parent
        commit = subprocess.run(["git", "-C", str(here), "rev-parse", "--short=12", "HEAD"], capture_output=True,
                                text=True, timeout=5)
        dirty = subprocess.run(["git", "-C", str(here), "status", "--porcelain", "--untracked-files=no"],
                               capture_output=True, text=True, timeout=5)
        if commit.returncode == 0:
            out["git commit"] = commit.stdout.strip() + (" (with local changes)" if dirty.stdout.strip() else "")
    except (OSError, subprocess.SubprocessError):
        pass
    if "git commit" not in out:  # an installed copy: the commit it was built from (setup.py writes it)
        built = Path(__file__).resolve().parent / "BUILD_COMMIT"
        if built.is_file():
            out["git commit"] = built.read_text().strip() + ", at install"
    for pkg in ("numpy", "scipy", "gtsam", "control", "filterpy"):
        try:
            out[pkg] = metadata.version(pkg)
        except metadata.PackageNotFoundError:
            out[pkg] = "not installed"
    out["python"] = platform.python_version()
    cpu = platform.processor()
    out["machine"] = f"{platform.system()} {platform.machine()}, {os.cpu_count()} CPUs" + (f" ({cpu})" if cpu else "")
    out["date"] = datetime.datetime.now(datetime.UTC).strftime("%Y-%m-%d %H:%M UTC")
    return out


def provenance_markdown(prov: dict | None = None) -> str:
    """The provenance as a Markdown list."""
    prov = provenance() if prov is None else prov
    return "Provenance:\n\n" + "\n".join(f"- {k}: {v}" for k, v in prov.items()) + "\n"
