"""The ``unigbp-bench`` argument parser: every command, option, default and help text, and the checks of
single option values (a range, a number). Option meanings and defaults come from the settings' field
metadata (:mod:`unigbp_bench.settings`) and :data:`unigbp_bench.spec.DEFAULTS`; nothing here runs a solve.
"""

from __future__ import annotations

import argparse
import dataclasses

from unigbp_bench.limits import DEFAULT_SEEDS, MAX_SEEDS, MAX_STUDY_STEPS
from unigbp_bench.settings import SCHEDULES, GBPSettings, GTSAMSettings, help_of
from unigbp_bench.spec import DEFAULTS

EPILOG = """\
examples:
  unigbp-bench specs                                  list the shipped specs
  unigbp-bench init my.toml                           write a commented starter spec
  unigbp-bench solve my.toml --plot my.png            solve it and draw the solution
  unigbp-bench solve exp1 --solver gbp --out exp1.npz solve a shipped spec with GBP
  unigbp-bench solve my.toml --solver gtsam           the same spec compiled again into GTSAM, solved there
  unigbp-bench verify --out results                   Theorem 1, claim by claim (T0-T5)
  unigbp-bench study exp1 --seeds 3 --out results     the paper's experiment 1 in closed loop
  unigbp-bench report --out results                   the main job: solve, verify and every study
  unigbp-bench sweep exp1 --grid weights.sigma_dynamics=1e-3,1e-2 --seeds 3 --out sw   a parameter sweep

A spec is a TOML file or the name of a shipped one; `unigbp-bench init my.toml` writes a starter spec
with every key explained (the full list: docs/model.md, section 8, in the source repository).
"""

class UsageError(Exception):
    """Bad command-line input: printed as one line, exit code 2."""


class _Parser(argparse.ArgumentParser):
    def error(self, message):  # one line, exit 2, and where to look
        raise UsageError(f"error: {message} (see `{self.prog} --help`)")


def _number(text: str, cast, ok, rule: str):
    """An option value: ``cast(text)``, refused with ``rule`` unless ``ok(value)``."""
    try:
        v = cast(text)
    except ValueError:
        kind = "a whole number" if cast is int else "a number"
        raise argparse.ArgumentTypeError(f"expected {kind}, got {text!r}") from None
    if not ok(v):
        raise argparse.ArgumentTypeError(f"{rule}, got {text}")
    return v


def _positive_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 1, "must be >= 1")


def _positive_float(text: str) -> float:
    return _number(text, float, lambda v: 0 < v < float("inf"), "must be a finite number > 0")


def _setting(cls, name: str):
    """An option value checked against the range of field ``name`` of settings class ``cls`` (its one home)."""
    bounds = next(f.metadata["range"] for f in dataclasses.fields(cls) if f.name == name)

    def parse(text: str) -> float:
        try:
            v = float(text)
        except ValueError:
            raise argparse.ArgumentTypeError(f"expected a number, got {text!r}") from None
        rule = bounds.broken(v) if v == v else "must be a number"
        if rule is not None:
            raise argparse.ArgumentTypeError(f"{rule}, got {text}")
        return v

    return parse


def _seeds(text: str) -> int:
    return _number(text, int, lambda v: 1 <= v <= MAX_SEEDS, f"must be between 1 and {MAX_SEEDS}")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="unigbp-bench", description="Gaussian Belief Propagation for multi-robot "
                "planning, control and estimation, checked against GTSAM, LQR and Kalman/RTS.",
                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("solve", help="solve one planning window of a spec",
                       description="Compile SPEC into a factor graph and solve it with GBP or GTSAM "
                       "(--solver gtsam compiles SPEC a second time, independently, into GTSAM's own factors; "
                       "--solver gtsam-ir solves GBP's own graph with GTSAM). "
                       "Prints iterations, convergence, the final change of the means, seconds and the "
                       "minimum inter-robot distance; --out writes x, u, r, cov_x as an .npz file.")
    s.add_argument("spec", metavar="SPEC", help="a spec file, or a shipped spec name (exp1, exp2, exp3)")
    s.add_argument("--solver", choices=("gbp", "gtsam", "gtsam-ir"), default="gbp",
                   help="backend: gbp (the GBP engine on the compiled graph), gtsam (the reference: the spec "
                   "compiled again, independently, into GTSAM's own factors and solved by GTSAM), gtsam-ir "
                   "(GTSAM on the very graph GBP solves, same factor code: a fast linear-algebra "
                   "cross-check) (default: %(default)s)")
    gbp, gtsam = DEFAULTS, {f.name: f.default for f in dataclasses.fields(GTSAMSettings)}
    s.add_argument("--schedule", choices=SCHEDULES,
                   help=f"GBP only: {help_of(GBPSettings, 'schedule')} (default: the spec's solver.schedule, else "
                   f"{gbp['solver.schedule']})")
    s.add_argument("--max-iters", type=_positive_int, metavar="K",
                   help=f"iteration limit (default: GBP the spec's solver.max_iters, else {gbp['solver.max_iters']}; "
                   f"GTSAM {gtsam['max_iters']} Gauss-Newton steps)")
    s.add_argument("--tol", type=_positive_float, metavar="T",
                   help=f"stop when the means change by less than T (default: GBP the spec's solver.tol, else "
                   f"{gbp['solver.tol']:g}; GTSAM {gtsam['tol']:g})")
    s.add_argument("--damping", type=_setting(GBPSettings, "damping"), metavar="B",
                   help=f"GBP only: {help_of(GBPSettings, 'damping')} (default: the spec's solver.damping, else "
                   f"{gbp['solver.damping']:g})")
    s.add_argument("--hard-dynamics", action="store_true",
                   help=f"GTSAM only: {help_of(GTSAMSettings, 'hard_dynamics')} (default: off, soft dynamics with "
                   "weights.sigma_dynamics)")
    s.add_argument("--out", metavar="FILE.npz", help="write the solution here: a regular file; a symbolic link is "
                   "written through; a folder, device or FIFO is refused (default: not written)")
    s.add_argument("--no-covariances", action="store_true",
                   help="skip the marginal covariances, no cov_x in --out (default: computed)")
    s.add_argument("--max-memory", type=_positive_float, metavar="GIB",
                   help="refuse, before any work, a problem estimated to need more memory than this, in GiB "
                   "(default: the memory available now)")
    s.add_argument("--plot", metavar="FILE.png", help="draw the solution here: paths, references, the robots' "
                   "discs at the closest approach; .png, .pdf or .svg (default: not drawn)")
    s.add_argument("--distributed", action="store_true",
                   help="GBP run by the robots over the spec's [comms] network (radius, failures, drops, delay); "
                   "prints and writes message and byte counts per robot (default: off, centralised)")
    _add_set(s)

    i = sub.add_parser("init", help="write a commented starter spec",
                       description="Write a commented starter spec to FILE: every key with its meaning, the "
                       "optional ones commented out at their defaults. Solve it with `unigbp-bench solve FILE "
                       "--plot FILE.png`.")
    i.add_argument("file", metavar="FILE", help="where to write the spec (.toml)")
    i.add_argument("--mode", choices=("tracking", "planning"), default="tracking",
                   help="tracking: two robots following a circle and a line; planning: two robots swapping "
                   "sides around each other, with collision factors (default: %(default)s)")
    i.add_argument("--force", action="store_true", help="overwrite FILE if it exists (default: refuse)")
    i.add_argument("--scenario", choices=("circle", "circle-swap"),
                   help="write a generated team scenario instead of the starter: circle, gbpplanner's (R robots "
                   "on a 50 m circle swapping to the antipodal points at 10 m/s, robot radius 1 m); circle-swap, "
                   "study comms' (2 m spacing, 2 m/s); planning mode, collision hinges (default: the starter)")
    i.add_argument("--robots", type=_positive_int, default=8, metavar="R",
                   help="--scenario: the team size, at least 2 (default: %(default)s)")
    i.add_argument("--formulation", choices=("paper", "gbpplanner"), default="paper",
                   help="--scenario: the window's formulation: paper (line references through a 10-step window) "
                   "or gbpplanner (15 variables over 40 steps, constant velocity, horizon prior) "
                   "(default: %(default)s)")

    sub.add_parser("specs", help="list the shipped specs")

    v = sub.add_parser("verify", help="check Theorem 1 claim by claim (T0-T5)",
                       description="Check each claim of Theorem 1 (T0-T5: docs/model.md section 5 in the source "
                       "repository) on the shipped specs and on K random specs per mode, with GBP and GTSAM "
                       "against the LQR and Kalman/RTS baselines. "
                       "Prints a table; writes DIR/verify.json and DIR/verify.md (a walkthrough with figures). "
                       "Exit code 0 when every claim is ok, 1 otherwise.")
    v.add_argument("--out", metavar="DIR", default="results", help="output folder (default: %(default)s)")
    v.add_argument("--seeds", type=_seeds, default=DEFAULT_SEEDS["verify"], metavar="K",
                   help=f"random specs per mode, 1 to {MAX_SEEDS} (default: %(default)s)")
    _add_executor(v, jobs_default="every core: the stages in parallel")

    st = sub.add_parser("study", help="closed loop on the paper's experiments or any spec (exp1, exp2, exp3, all, "
                        "PATH.toml)",
                        description="Run the GBP controller and the classical KF -> LQR stacks in closed loop "
                        "on a simulated plant with noisy sensors, K seeds each, and write DIR/<study>/metrics.csv, "
                        "metrics.md (exp1: with the paper's Table I beside ours), trajectories.npz and figures. "
                        "A spec path writes DIR/<spec file stem>/.")
    st.add_argument("name", nargs="+", metavar="STUDY",
                    help="exp1 (circles, tracking), exp2 (circles, planning), exp3 (crossing lines), all, "
                    "or a spec file (several allowed); comms: distributed GBP on a circle swap as the network "
                    "degrades (gamma, radius, team size); team: distributed GBP, centralised GBP and the exact MAP "
                    "(GTSAM) of the same windows at team sizes 8, 16, ... up to --max-robots")
    st.add_argument("--seeds", type=_seeds, metavar="K",
                    help=f"noise seeds, 1 to {MAX_SEEDS}, so that mean ± std means something "
                    f"(default: {DEFAULT_SEEDS['study']}; study comms: {DEFAULT_SEEDS['comms']})")
    st.add_argument("--duration", type=_positive_float, metavar="S",
                    help=f"closed-loop length in seconds, one control step to {MAX_STUDY_STEPS} steps "
                    "(default: the spec's time.duration)")
    st.add_argument("--out", metavar="DIR", default="results", help="output folder (default: %(default)s)")
    st.add_argument("--spec", metavar="SPEC",
                    help="comms: sweep gamma and radius on this spec (default: the circle swap, gamma, radius and "
                    "team size)")
    st.add_argument("--max-robots", type=_positive_int, metavar="R",
                    help="comms, team: the largest team of the team-size sweep, (comms 4, team 8), ... doubling up "
                    "to R (default: 32; --failures and --radii run their table's 21 and 30 robots)")
    st.add_argument("--scenario", choices=("circle", "circle-swap"),
                    help="team: the scenario (see `unigbp-bench init --help`) (default: circle-swap; circle, "
                    "gbpplanner's, with --failures and --radii)")
    st.add_argument("--formulation", choices=("paper", "gbpplanner"),
                    help="team: the scenario's formulation (see `unigbp-bench init --help`) (default: paper; "
                    "gbpplanner with --failures and --radii)")
    st.add_argument("--failures", action="store_true",
                    help="team: gbpplanner's Table 2 failure sweep instead (21 robots on their circle, gamma 0..0.9, "
                    "by default in the gbpplanner formulation), their numbers beside ours")
    st.add_argument("--radii", action="store_true",
                    help="team: gbpplanner's Table 1 radius sweep instead (30 robots on their circle, comms radius "
                    "20, 40, 60, 80 m, by default in the gbpplanner formulation), their makespan, distance and LDJ "
                    "beside ours")
    st.add_argument("--iters", type=_positive_int, metavar="K",
                    help="team: the per-step budget, outer steps (a chain pass and --exchanges exchanges) of "
                    "distributed GBP, and iterations of centralised GBP, per half control step (default: 10). More "
                    "brings the makespan nearer the exact MAP's and costs time per step (docs/results.md, team scale)")
    st.add_argument("--exchanges", type=_positive_int, metavar="K",
                    help="team: exchanges of the hinge messages per outer step of distributed GBP (default: 2, "
                    "gbpplanner's external rate at dt = 0.2 s: 100 rounds per second). 1 is cheaper and slower "
                    "to the goals (docs/results.md, team scale)")
    st.add_argument("--carry", choices=("past", "belief"), default="past",
                    help="exp1, exp2, exp3, a spec file: what the receding GBP controller carries into the next "
                    "window: past, the message from "
                    "the past (the filtered estimate); belief, the window's belief of the next state, an "
                    "ablation that counts the control costs again in every window (docs/model.md, section 6) "
                    "(default: %(default)s)")
    _add_set(st)
    _add_executor(st, jobs_default="every core: the (seed, controller) runs in parallel, the same tables as "
                  "--jobs 1 but for wall times")

    b = sub.add_parser("bench", help="GBP vs GTSAM timings, as ratios in one run",
                       description="Time GBP and GTSAM side by side on the same graphs (median of several runs "
                       "after a warm-up): linear-200, paper-2000, collision-200, closed-loop-exp1 and scale "
                       "(2..128 robots). Writes DIR/bench.json, bench.md and bench.png (time vs graph size).")
    b.add_argument("--out", metavar="DIR", default="results", help="output folder (default: %(default)s)")
    b.add_argument("--quick", action="store_true",
                   help="two cases, fewer repeats: 4-10 s on 2 cores (default: off, every case, a few minutes)")

    r = sub.add_parser("report", help="the main job: every shipped spec with GBP and GTSAM, and verify",
                       description="Solve every shipped spec with GBP and with GTSAM, run the theorem study "
                       "(as `verify`), and write DIR/REPORT.md linking every table and figure.")
    r.add_argument("--out", metavar="DIR", default="results", help="output folder (default: %(default)s)")
    _add_executor(r, jobs_default="every core: the verify stages and the studies' runs in parallel, the same "
                  "tables as --jobs 1 but for wall times")

    sw = sub.add_parser("sweep", help="a spec over a grid of --set values x seeds, on a process pool or Dask",
                        description="Run SPEC for every point of the Cartesian grid of the --grid values and every "
                        "seed, as independent tasks (content-hashed: a rerun runs only the missing ones; a task "
                        "that raises is retried, then reported). Writes DIR/sweep.csv, sweep.md, sweep.tex (mean "
                        "± std over seeds per grid point) and a figure per swept key.")
    sw.add_argument("spec", metavar="SPEC", help="a spec file, or a shipped spec name (exp1, exp2, exp3)")
    sw.add_argument("--grid", action="append", metavar="KEY=V1,V2,...", required=True,
                    help="a swept spec key and its values, as TOML (repeatable: the grid is their product; "
                    "required, no default)")
    sw.add_argument("--seeds", type=_seeds, default=DEFAULT_SEEDS["sweep"], metavar="K",
                    help=f"seeds per grid point, 1 to {MAX_SEEDS} (default: %(default)s)")
    sw.add_argument("--what", choices=("solve", "study"), default="solve",
                    help="solve: one window by GTSAM and GBP; study: the closed loop per controller "
                    "(default: %(default)s)")
    sw.add_argument("--retries", type=_nonneg_int, default=1, metavar="R",
                    help="extra attempts of a task that raised (default: 1)")
    sw.add_argument("--out", metavar="DIR", required=True,
                    help="output folder; tasks/ keeps finished tasks (required, no default)")
    _add_set(sw)
    _add_executor(sw, jobs_default="every core")
    return p


def _nonneg_int(text: str) -> int:
    return _number(text, int, lambda v: v >= 0, "must be >= 0")


def _add_set(parser) -> None:
    parser.add_argument("--set", action="append", default=None, metavar="KEY=VALUE", dest="overrides",
                        help="override a spec key, value as TOML (repeatable), e.g. --set weights.sigma_dynamics=1e-4 "
                        "--set time.horizon=100 --set 'robots[0].start=[0,0,0,0]' (default: the spec as written)")


def _add_executor(parser, jobs_default: str) -> None:
    parser.add_argument("--jobs", type=_positive_int, metavar="N", help=f"worker processes (default: {jobs_default})")
    parser.add_argument("--executor", choices=("local", "dask"), default="local",
                        help="local process pool or dask.distributed (extra [cluster]) (default: %(default)s)")
    parser.add_argument("--scheduler", metavar="ADDR",
                        help="with --executor dask: an existing scheduler, e.g. tcp://host:8786 (default: a "
                        "LocalCluster on this machine)")
