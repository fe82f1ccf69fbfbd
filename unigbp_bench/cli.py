"""``unigbp-bench``: the command line, a thin layer over :mod:`unigbp_bench.api`.

Exit codes: 0 success; 1 a result that is not what was asked (GBP did not converge or diverged,
a study claim failed); 2 bad input (spec, option, file), reported on one line without a traceback.
"""

from __future__ import annotations

import argparse
import dataclasses
import os
import sys

from unigbp_bench.io import ensure_writable, printable
from unigbp_bench.limits import DEFAULT_SEEDS, GIB, MAX_SEEDS, MAX_STUDY_STEPS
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

A spec is a TOML file (docs/model.md, section 8 lists every key) or the name of a shipped one.
"""


def study_names() -> tuple[str, ...]:
    """The closed-loop studies ``study all`` runs (``unigbp_bench.studies.experiments.STUDIES``), each on the
    shipped spec of its name; imported only when asked, so that ``--help`` loads no study code."""
    from unigbp_bench.studies.experiments import STUDIES

    return tuple(STUDIES)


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

    sub.add_parser("specs", help="list the shipped specs")

    v = sub.add_parser("verify", help="check Theorem 1 claim by claim (T0-T5)",
                       description="Check each claim of docs/model.md section 5 (T0-T5) on the shipped specs and on "
                       "K random specs per mode, with GBP and GTSAM against the LQR and Kalman/RTS baselines. "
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
                    "degrades (gamma, radius, team size)")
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
    st.add_argument("--max-robots", type=_positive_int, default=32, metavar="R",
                    help="comms: the largest team of the team-size sweep, 4, 8, ... doubling up to R "
                    "(default: %(default)s)")
    st.add_argument("--carry", choices=("past", "belief"), default="past",
                    help="what the receding GBP controller carries into the next window: past, the message from "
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


def _executor_options(args, default_jobs: int | None) -> dict:
    from unigbp_bench.executor import check

    if args.scheduler and args.executor != "dask":
        raise UsageError("error: --scheduler needs --executor dask")
    check(args.executor)  # before any work
    return {"executor": args.executor, "jobs": args.jobs if args.jobs is not None else default_jobs,
            "scheduler": args.scheduler}


def _cmd_solve(args) -> int:
    from unigbp_bench.io import check_output_file
    from unigbp_bench.limits import check_solve
    from unigbp_bench.spec import find_spec, load_spec

    # everything a user can get wrong is refused here, before the graph is built (and the solvers imported)
    _refuse_incompatible(args)
    if args.distributed:
        _refuse_for_distributed(args)
    if args.plot:
        _check_plot_path(args.plot)
    path = find_spec(args.spec)
    spec = load_spec(path, args.overrides)
    if args.out:
        check_output_file(args.out)
    covariances = not args.no_covariances
    budget = None if args.max_memory is None else int(args.max_memory * GIB)
    check_solve(spec, args.solver, covariances=covariances, budget=budget)

    from unigbp_bench import api
    from unigbp_bench.solvers.gbp import GBPDivergence
    from unigbp_bench.solvers.gtsam_backend import SolverError

    try:
        options = {"max_iters": args.max_iters, "tol": args.tol, "covariances": covariances}
        if args.solver == "gbp":
            options.update(schedule=args.schedule, damping=args.damping, distributed=args.distributed)
        else:
            options.update(hard_dynamics=args.hard_dynamics or None)
        sol = api.solve(spec, solver=args.solver, **options)
    except (GBPDivergence, SolverError) as e:
        print(printable(f"error: {args.spec}: {e}"), file=sys.stderr)
        return 1
    print(api.summary(sol))
    print(printable(f"  spec file       {path.resolve()}"))
    if args.out:
        written = api.write_npz(sol, args.out)
        print(printable(f"  wrote           {written}") + ("" if sol.converged else "  (converged = False)"))
    if args.plot:
        from unigbp_bench.studies.figures import solution_figure

        print(printable(f"  plotted         {solution_figure(sol, args.plot)}"))
    if not sol.converged:
        steps, hint = ("outer steps", "") if args.distributed else \
            ("iterations", "; try --max-iters, --damping 0.5 or --schedule sweep")
        print(printable(f"warning: {args.spec}: not converged after {sol.iterations} {steps} (final change "
                        f"{sol.final_change:.3g}){hint}"), file=sys.stderr)
        return 1
    return 0


#: solve options that only one backend has: option -> (its attribute, the solver it needs)
_SOLVER_ONLY = {"--hard-dynamics": ("hard_dynamics", ("gtsam", "gtsam-ir")), "--schedule": ("schedule", ("gbp",)),
                "--damping": ("damping", ("gbp",))}


def _refuse_incompatible(args) -> None:
    """Refuse, in one line, an option the chosen backend would silently ignore."""
    for flag, (attr, needs) in _SOLVER_ONLY.items():
        if getattr(args, attr) not in (None, False) and args.solver not in needs:
            raise UsageError(f"error: {flag} is for --solver {' or '.join(needs)} only, not --solver {args.solver} "
                             "(see `unigbp-bench solve --help`)")


def _check_plot_path(path: str) -> None:
    from pathlib import Path

    if Path(path).suffix.lower() not in (".png", ".pdf", ".svg"):
        raise UsageError(f"error: --plot {path}: expected a .png, .pdf or .svg file name "
                         "(see `unigbp-bench solve --help`)")
    ensure_writable(Path(path).parent)


def _cmd_init(args) -> int:
    from pathlib import Path

    from unigbp_bench.io import atomic_write_text
    from unigbp_bench.starter import starter_spec

    path = Path(args.file)
    if path.exists() and not args.force:
        raise UsageError(f"error: {path} exists already; choose another FILE or add --force to overwrite it")
    if path.is_dir():
        raise UsageError(f"error: {path} is a folder; give a file name such as {path / 'my.toml'}")
    atomic_write_text(path, starter_spec(args.mode, name=path.stem or None, file=path.name))
    print(f"wrote {path} ({args.mode} mode, commented); next: unigbp-bench solve {path} --plot "
          f"{path.with_suffix('.png')}")
    return 0


def _refuse_for_distributed(args) -> None:
    """``solve --distributed`` runs GBP's robots schedule: refuse, in one line, the options it cannot take."""
    if args.solver != "gbp" or args.hard_dynamics or args.schedule not in (None, "robots", "sweep"):
        raise UsageError("error: --distributed runs GBP's robots schedule (no --solver gtsam, --hard-dynamics "
                         "or another --schedule) (see `unigbp-bench solve --help`)")


def _cmd_specs(args) -> int:
    from unigbp_bench.spec import load_spec, shipped_specs

    for name, path in shipped_specs().items():
        spec = load_spec(path)
        print(f"{name:8s} {spec.name:28s} {spec.mode:9s} {spec.n_robots} robots, N = {spec.horizon}, "
              f"dt = {spec.dt:g}  ({path})")
    return 0


def _cmd_verify(args) -> int:
    from unigbp_bench.studies.verify import run_verify

    return run_verify(ensure_writable(args.out), seeds=args.seeds, **_executor_options(args, None))


def _cmd_study(args) -> int:
    from unigbp_bench.limits import check_duration
    from unigbp_bench.spec import find_spec, load_spec

    if args.name == ["comms"]:
        from unigbp_bench.studies.comms import run_comms

        return run_comms(ensure_writable(args.out), seeds=args.seeds or DEFAULT_SEEDS["comms"], spec=args.spec,
                         max_robots=args.max_robots)
    if "comms" in args.name:
        raise UsageError("error: study comms runs on its own (its own sweeps); give it alone")
    # a shipped study runs the shipped spec of its own name (studies.experiments.STUDIES, tested), whatever the
    # working folder holds; every spec, --set and --duration is checked before any study runs
    names = [n for name in args.name for n in (list(study_names()) if name == "all" else [name])]
    options = _executor_options(args, None)
    for n in names:
        path = find_spec(n)
        spec = load_spec(path, args.overrides or ())
        if args.duration is not None:
            check_duration(spec, args.duration)
        print(printable(f"{n}: spec file {path}"))
    from unigbp_bench.studies.experiments import run_studies

    return run_studies(names, ensure_writable(args.out), seeds=args.seeds or DEFAULT_SEEDS["study"],
                       duration=args.duration, overrides=args.overrides or (), carry=args.carry, **options)


def _cmd_sweep(args) -> int:
    from unigbp_bench.studies.sweep import run_sweep

    options = _executor_options(args, None)
    return run_sweep(args.spec, args.grid, ensure_writable(args.out), seeds=args.seeds, what=args.what,
                     sets=args.overrides or [], retries=args.retries, **options)


def _cmd_bench(args) -> int:
    from unigbp_bench.studies.bench import run_bench

    return run_bench(ensure_writable(args.out), quick=args.quick)


def _cmd_report(args) -> int:
    from unigbp_bench.studies.report import run_report

    return run_report(ensure_writable(args.out), **_executor_options(args, None))


def main(argv=None) -> int:
    """Run the command line; returns the exit code (0 ok, 1 not converged / could not finish, 2 bad input).

    Every failure a user can cause ends here as one line on stderr, with terminal control characters
    escaped, and no traceback.
    """
    from unigbp_bench.executor import ExecutorError
    from unigbp_bench.io import OutputError
    from unigbp_bench.limits import LimitError
    from unigbp_bench.spec import SpecError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        handler = {"solve": _cmd_solve, "specs": _cmd_specs, "verify": _cmd_verify, "study": _cmd_study,
                   "bench": _cmd_bench, "report": _cmd_report, "sweep": _cmd_sweep,
                   "init": _cmd_init}[args.command]
        return handler(args)
    except (SpecError, UsageError, LimitError) as e:
        print(printable(str(e)), file=sys.stderr)
        return 2
    except ExecutorError as e:
        print(printable(f"error: {e}"), file=sys.stderr)
        return 2
    except BrokenPipeError:  # `unigbp-bench solve exp1 | head -1`: the reader left; say nothing more
        os.dup2(os.open(os.devnull, os.O_WRONLY), sys.stdout.fileno())
        return 1
    except OSError as e:  # OutputError, and any other file the system refused (disk full, permissions)
        where = "" if e.filename is None else f"{e.filename}: "
        text = str(e) if isinstance(e, OutputError) else f"{where}{e.strerror or e}"
        print(printable(f"error: {text}"), file=sys.stderr)
        return 2
    except MemoryError:
        print("error: out of memory (the estimate of `solve --max-memory` was too low for this machine, or another "
              "process took the memory); nothing half-written was left", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print("interrupted: finished outputs are kept, nothing half-written was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
