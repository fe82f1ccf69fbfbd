"""What a verify run shows and writes: the table rows and their verdicts, the two figures (GBP's error
per iteration on exp1, the T2 and T4 series), the walkthrough's text per claim family and
:func:`write_outputs` (``verify.json``, ``verify.md`` and the figures, drawn again only when the
claims or the code changed).
"""

from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from unigbp_bench import tables
from unigbp_bench.graph import compile_spec
from unigbp_bench.io import atomic_savefig, atomic_write_text
from unigbp_bench.solvers.gbp import solve_gbp
from unigbp_bench.solvers.gtsam_spec import solve_window as solve_gtsam
from unigbp_bench.spec import load_spec
from unigbp_bench.studies.verify.claims import TOL, Claim, deviation

VERDICTS = {("must-hold", True): "holds", ("must-hold", False): "FAILS",
            ("must-fail", True): "fails, as stated", ("must-fail", False): "HOLDS (stated to fail)",
            ("report", True): "reported", ("report", False): "not finite"}


def claim_rows(claims: list[Claim]) -> list[dict]:
    """One table row per claim: its verdict and its figure, with what that figure is.

    A must-hold or must-fail claim's figure is its largest absolute deviation, judged against the
    tolerance; a report claim's is its headline value (``unit``), with the deviation beside it where
    the claim has one (``deviation_label``).
    """
    rows = []
    for c in claims:
        solvers = [k for k in ("gbp", "gtsam") if k in c.detail]
        per = "; ".join(f"{s}: {_worst(c.detail[s]):.2e}" for s in solvers)
        if c.id.startswith("T0") and c.kind == "must-hold":
            per = "gbp vs gtsam"
        if c.kind == "report" and c.value is not None:
            figure, what = c.value, c.unit
            if c.deviation_label:
                what += f"; {c.deviation_label}: {tables.fmt(float(c.max_abs_deviation), 3)}"
        else:
            figure, what = c.max_abs_deviation, "max abs deviation" + (" (must exceed the tolerance)"
                                                                      if c.kind == "must-fail" else "")
        rows.append({"id": c.id, "kind": c.kind, "verdict": VERDICTS[(c.kind, c.ok)], "figure": figure,
                     "what the figure is": what, "tolerance": "-" if c.tolerance is None else c.tolerance,
                     "cases": c.cases, "by solver": per or "-"})
    return rows


def _worst(d) -> float:
    if isinstance(d, dict):
        return max((_worst(v) for v in d.values()), default=0.0)
    return float(d)


def _error_curves(path: Path):
    """GBP's error against the GTSAM solution per iteration and schedule on exp1: positions (m) and
    inputs (m/s²) in two panels."""
    from unigbp_bench.studies.figures import DPI, figure_style

    spec = load_spec("exp1")
    g = compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    offs = g.offsets
    cols = {kind: (offs[g.ids(kind)[g.ids(kind) >= 0]][:, None] + np.arange(2)).ravel() for kind in ("x", "u")}

    def part(values, kind):  # the first two components (position; input) of every variable of a kind
        return np.asarray(values)[cols[kind]]

    with figure_style() as plt:
        fig, axes = plt.subplots(1, 2, figsize=(11, 3.8), sharex=True)
        for schedule, style in (("flood", {"ls": "-", "lw": 2.6}), ("sweep", {"ls": "--", "marker": "o", "lw": 1.2})):
            err = {"p": [], "u": []}

            def record(it, mu, err=err):
                err["p"].append(deviation(part(mu, "x"), part(ref.values, "x")))
                err["u"].append(deviation(part(mu, "u"), part(ref.values, "u")))

            solve_gbp(g, schedule=schedule, tol=1e-13, max_iters=400, covariances=False, callback=record)
            for ax, key in zip(axes, ("p", "u"), strict=True):
                ax.semilogy(np.arange(1, len(err[key]) + 1), np.maximum(err[key], 1e-16), label=schedule, **style)
        for ax, what in zip(axes, ("max |p_GBP - p_GTSAM| (m)", "max |u_GBP - u_GTSAM| (m/s²)"), strict=True):
            ax.axhline(TOL, color="k", ls=":", lw=1, label=f"tolerance {TOL:g}")
            ax.set(xlabel="iteration (sweep: one forward-backward pass)", ylabel=what)
        axes[0].set_title("positions")
        axes[1].set_title("inputs")
        axes[1].legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        fig.suptitle("exp1 (N = 200, 2 robots): GBP error against GTSAM by schedule")
        fig.tight_layout()
    atomic_savefig(fig, path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


def series_figure(claims: list[Claim], path: Path):
    """``verify_series.png``: T2's first gain against dlqr's by horizon N, and T4's first-input gap by
    measurement precision, from the claims' details."""
    from unigbp_bench.studies.figures import DPI, figure_style

    c2 = next(c for c in claims if c.id == "T2-dlqr-limit")
    c4 = next(c for c in claims if c.id == "T4-joint-gap")
    with figure_style() as plt:
        fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))
        s2 = c2.detail["max_abs_gain_difference_by_N"]
        a.loglog([int(k) for k in s2], list(s2.values()), "o-", label="exp1 weights")
        a.margins(0.08)  # keep the end points (N = 5 included) inside the axes
        a.set_xlabel("horizon N (steps)")
        a.set_ylabel("max |K_0(N) - K_dlqr|\n(gain entries, 1/s² and 1/s)")
        a.set_title("T2: the first gain tends to dlqr")
        a.legend()
        gaps = c4.detail["gap_by_measurement_precision"]
        for solver, s4 in sorted(gaps.items(), key=lambda kv: kv[0] != "gtsam"):  # the reference wide, below
            style = {"ls": "-", "marker": "o", "lw": 2.6, "ms": 7} if solver == "gtsam" else \
                {"ls": "--", "marker": "x", "lw": 1.2, "ms": 7}
            b.loglog([float(k) for k in s4], list(s4.values()), label=solver, **style)
        b.set_xlabel("measurement precision, 1 / std² (1/m²)")
        b.set_ylabel("|u_0 joint - u_0 KF+LQR| (m/s²)")
        b.set_title("T4: joint MAP vs certainty equivalence")
        b.margins(0.08)
        b.legend()
        fig.tight_layout()
    atomic_savefig(fig, path, dpi=DPI, bbox_inches="tight")
    plt.close(fig)


WALKTHROUGH = {
    "T0": "**T0, backend agreement.** The linear part of every graph is one sparse SPD system that GTSAM "
          "solves exactly. GBP passes messages until its belief means stop changing; on trees (no collision "
          "factors) it is exact, covariances included. On loopy graphs only the means are guaranteed.",
    "T1": "**T1, estimation.** Clamp the inputs, drop the control costs, put a measurement on every step: "
          "the graph is a linear-Gaussian state-space model and its MAP is the Kalman filter followed by "
          "the RTS smoother, with the full state measured and with positions only (C = [I_2 0]). filterpy's own "
          "smoother drops B u and is wrong here. In closed loop the receding controller carries the message from "
          "the past into each window (x_k's belief from its start prior and measurement, sent through the dynamics "
          "with the applied input): its estimate is the Kalman filter's at every step. Carrying the window's belief "
          "instead (the ablation) counts the window's control costs again in every window, and is not.",
    "T2": "**T2, control.** Without measurements the tracking graph's MAP inputs are the finite-horizon LQR's. "
          "Soft dynamics are a second input with weight sigma_dynamics^-2; hard dynamics the plain LQR.",
    "T3": "**T3, the paper's own graph.** Eq. (25) ties r_k to x_k by Q and to the reference by Q: "
          "marginalising r halves the weight. The corrected weights hold to solver precision; the paper's "
          "literal eq. (28) does not.",
    "T4": "**T4, one window for estimation and control.** The tracking costs also pull the state estimate, so "
          "the joint MAP is not 'KF, then LQR'; the gap shrinks as measurements grow precise. In closed loop the "
          "controller acts on that window belief: T4-closed-loop measures how far it is from the filtered estimate "
          "and what it costs against KF + LQR on the same noise.",
    "T5": "**T5, distributed GBP.** The robots run the graph as a team: each owns its variables and factors (a "
          "factor between two robots belongs to the lower-index one), solves its own chain exactly and exchanges "
          "messages with the robots within its radius. On an ideal network that is the centralised schedule; "
          "messages stay local, their volume per robot does not grow with the team, and failures cost safety.",
}


def _document(claims: list[Claim]) -> str:
    """``verify.json``'s text: every claim as a dict."""
    return json.dumps({"claims": [c.as_dict() for c in claims]}, indent=2)


def _figures_key(doc: str, out: Path):
    """(figure paths, key file, key) of verify's two figures for the claims of ``doc`` (:func:`_document`),
    drawn again only when the claims or the code changed."""
    from unigbp_bench.cache import cache_key

    out = Path(out)
    key = cache_key("verify-figures", {"claims": doc})
    return [out / "verify_gbp_error.png", out / "verify_series.png"], out / ".cache" / "verify-figures.key", key


def figures_current(claims: list[Claim], out: Path) -> bool:
    """Whether verify's figures in ``out`` are those of these claims and this code (a rerun reads them)."""
    from unigbp_bench.studies.figures import figures_up_to_date

    return figures_up_to_date(*_figures_key(_document(claims), out))


def draw_figures(claims: list[Claim], out: Path, doc: str | None = None) -> None:
    """Draw verify's two figures into ``out`` (the GBP error per iteration, the T2/T4 series) unless they
    are current; the report hands this to a worker. ``doc``: the claims' :func:`_document`, if made."""
    from unigbp_bench.studies.figures import figures_up_to_date, record_figures

    figs, key_file, key = _figures_key(_document(claims) if doc is None else doc, out)
    if not figures_up_to_date(figs, key_file, key):
        _error_curves(figs[0])
        series_figure(claims, figs[1])
        record_figures(key_file, key)


def write_outputs(claims: list[Claim], out: Path, figures: bool = True) -> None:
    """``verify.json``, ``verify.md`` and (``figures``; else the caller draws them with
    :func:`draw_figures`) the two figures, in ``out``."""
    out = Path(out)
    doc = _document(claims)
    atomic_write_text(out / "verify.json", doc)
    if figures:
        draw_figures(claims, out, doc)
    rows = claim_rows(claims)
    md = ["# Theorem 1, claim by claim", "",
          "Generated by `unigbp-bench verify`. Each claim of docs/model.md section 5 is checked on the shipped "
          "specs and on random specs: `must-hold` claims pass when the largest deviation is within the "
          "tolerance, for GBP and for GTSAM; `must-fail` claims pass when the statement is shown false; "
          "`report` claims are measured series.", "", tables.markdown(rows, digits=3), ""]
    for key, text in WALKTHROUGH.items():
        md += [text, ""]
        for c, row in zip(claims, rows, strict=True):
            if c.id.startswith(key):
                tol = "" if c.tolerance is None else f" (tolerance {c.tolerance:g})"
                what = row["what the figure is"]
                md.append(f"- `{c.id}`: {c.statement}. {what[:1].upper() + what[1:]}: "
                          f"{tables.fmt(float(row['figure']), 3)}{tol}, over {c.cases} cases: **{row['verdict']}**.")
        if key == "T0":
            md += ["", "![GBP error per iteration](verify_gbp_error.png)"]
        if key == "T4":
            md += ["", "![T2 gain limit and T4 gap](verify_series.png)"]
        md.append("")
    md.append("Full numbers per case and solver: [verify.json](verify.json).")
    atomic_write_text(out / "verify.md", "\n".join(md) + "\n")
