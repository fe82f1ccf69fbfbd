"""``unigbp-bench``: the command line, a thin layer over :mod:`unigbp_bench.api`.

Exit codes: 0 success; 1 a result that is not what was asked (GBP did not converge or diverged,
a study claim failed); 2 bad input (spec, option, file), reported on one line without a traceback.
"""

from __future__ import annotations

import argparse
import sys

from unigbp_bench.io import ensure_writable
from unigbp_bench.settings import SCHEDULES

EPILOG = """\
examples:
  unigbp-bench specs                                  list the shipped specs
  unigbp-bench solve exp1 --solver gbp --out exp1.npz solve a shipped spec with GBP
  unigbp-bench solve my.toml --solver gtsam           the same graph, solved by GTSAM
  unigbp-bench verify --out results                   Theorem 1, claim by claim (T0-T4)
  unigbp-bench study exp1 --seeds 3 --out results     the paper's experiment 1 in closed loop
  unigbp-bench report --out results                   the main job: solve, verify and every study

A spec is a TOML file (see the README for every key) or the name of a shipped one.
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


def _fraction(text: str) -> float:
    return _number(text, float, lambda v: 0.0 <= v < 1.0, "must be in [0, 1)")


def build_parser() -> argparse.ArgumentParser:
    p = _Parser(prog="unigbp-bench", description="Gaussian Belief Propagation for multi-robot "
                "planning, control and estimation, checked against GTSAM, LQR and Kalman/RTS.",
                epilog=EPILOG, formatter_class=argparse.RawDescriptionHelpFormatter)
    sub = p.add_subparsers(dest="command", metavar="COMMAND", parser_class=_Parser)

    s = sub.add_parser("solve", help="solve one planning window of a spec",
                       description="Compile SPEC into a factor graph and solve it with GBP or GTSAM. "
                       "Prints iterations, convergence, the final change of the means, seconds and the "
                       "minimum inter-robot distance; --out writes x, u, r, cov_x as an .npz file.")
    s.add_argument("spec", metavar="SPEC", help="a spec file, or a shipped spec name (exp1, exp2, exp3)")
    s.add_argument("--solver", choices=("gbp", "gtsam"), default="gbp", help="default: gbp")
    s.add_argument("--schedule", choices=SCHEDULES,
                   help="GBP message schedule: sweep/robots (each robot's chain exactly, then messages between "
                   "robots), cluster (all robots of a step as one node; small teams), flood (textbook) "
                   "(default: the spec's, else sweep)")
    s.add_argument("--max-iters", type=_positive_int, metavar="K", help="iteration limit")
    s.add_argument("--tol", type=_positive_float, metavar="T",
                   help="stop when the means change by less than T (default 1e-9)")
    s.add_argument("--damping", type=_fraction, metavar="B", help="GBP message damping in [0, 1)")
    s.add_argument("--hard-dynamics", action="store_true",
                   help="GTSAM: dynamics as exact constraints (noiseModel.Constrained)")
    s.add_argument("--out", metavar="FILE.npz", help="write the solution here")
    s.add_argument("--distributed", action="store_true",
                   help="GBP run by the robots over the spec's [comms] network (radius, failures, drops, delay); "
                   "prints and writes message and byte counts per robot (default: off, centralised)")

    sub.add_parser("specs", help="list the shipped specs")

    v = sub.add_parser("verify", help="check Theorem 1 claim by claim (T0-T4)",
                       description="Check each claim of MODEL.md section 5 (T0-T4) on the shipped specs and on "
                       "K random specs per mode, with GBP and GTSAM against the LQR and Kalman/RTS baselines. "
                       "Prints a table; writes DIR/verify.json and DIR/verify.md (a walkthrough with figures). "
                       "Exit code 0 when every claim is ok, 1 otherwise.")
    v.add_argument("--out", metavar="DIR", default="results", help="output folder (default: results)")
    v.add_argument("--seeds", type=_positive_int, default=2, metavar="K",
                   help="random specs per mode (default: 2)")

    st = sub.add_parser("study", help="the paper's experiments in closed loop (exp1, exp2, exp3, all)",
                        description="Run the GBP controller and the classical KF -> LQR stacks in closed loop "
                        "on a simulated plant with noisy sensors, K seeds each, and write DIR/<study>/metrics.csv, "
                        "metrics.md (with the paper's Table I beside ours), trajectories.npz and figures.")
    st.add_argument("name", choices=("exp1", "exp2", "exp3", "all", "comms"), metavar="STUDY",
                    help="exp1 (circles, tracking), exp2 (circles, planning), exp3 (crossing lines), or all; "
                    "comms: distributed GBP on a circle swap as the network degrades (gamma, radius, team size)")
    st.add_argument("--seeds", type=_positive_int, default=1, metavar="K", help="noise seeds (default: 1)")
    st.add_argument("--duration", type=_positive_float, metavar="S",
                    help="closed-loop length in seconds (default: the spec's time.duration)")
    st.add_argument("--out", metavar="DIR", default="results", help="output folder (default: results)")
    st.add_argument("--spec", metavar="SPEC",
                    help="comms: sweep gamma and radius on this spec (default: the circle swap, gamma, radius and "
                    "team size)")
    st.add_argument("--max-robots", type=_positive_int, default=32, metavar="R",
                    help="comms: the largest team of the team-size sweep, 4, 8, ... doubling up to R "
                    "(default: %(default)s)")

    b = sub.add_parser("bench", help="GBP vs GTSAM timings, as ratios in one run",
                       description="Time GBP and GTSAM side by side on the same graphs (median of several runs "
                       "after a warm-up): linear-200, paper-2000, collision-200, closed-loop-exp1 and scale "
                       "(2..128 robots). Writes DIR/bench.json, bench.md and bench.png (time vs graph size).")
    b.add_argument("--out", metavar="DIR", default="results", help="output folder (default: results)")
    b.add_argument("--quick", action="store_true", help="fewer repeats and cases (about 20 s)")

    r = sub.add_parser("report", help="the main job: every shipped spec with GBP and GTSAM, and verify",
                       description="Solve every shipped spec with GBP and with GTSAM, run the theorem study "
                       "(as `verify`), and write DIR/REPORT.md linking every table and figure.")
    r.add_argument("--out", metavar="DIR", default="results", help="output folder (default: results)")
    return p


def _cmd_solve(args) -> int:
    from unigbp_bench import api
    from unigbp_bench.solvers.gbp import GBPDivergence
    from unigbp_bench.solvers.gtsam_backend import SolverError

    graph = api.as_graph(args.spec)
    if args.distributed:
        return _solve_distributed(args, graph)
    try:
        options = {"max_iters": args.max_iters, "tol": args.tol}
        if args.solver == "gbp":
            options.update(schedule=args.schedule, damping=args.damping)
        else:
            options.update(hard_dynamics=args.hard_dynamics or None)
        sol = api.solve(graph, solver=args.solver, **options)
    except (GBPDivergence, SolverError) as e:
        print(f"error: {args.spec}: {e}", file=sys.stderr)
        return 1
    print(api.summary(sol))
    if args.out:
        path = api.write_npz(sol, args.out)
        print(f"  wrote           {path}" + ("" if sol.converged else "  (converged = False)"))
    if not sol.converged:
        print(f"warning: {args.spec}: not converged after {sol.iterations} iterations (final change "
              f"{sol.final_change:.3g}); try --max-iters, --damping 0.5 or --schedule sweep", file=sys.stderr)
        return 1
    return 0


def _solve_distributed(args, graph) -> int:
    """``solve --distributed``: :class:`~unigbp_bench.solvers.distributed.DistributedGBP` with the spec's
    ``[comms]`` table; the counters are printed and written beside the solution."""
    from unigbp_bench import api
    from unigbp_bench.settings import CommsSettings, GBPSettings
    from unigbp_bench.solvers.distributed import npz_arrays, solve_distributed, summary_lines
    from unigbp_bench.solvers.gbp import GBPDivergence

    if args.solver != "gbp" or args.hard_dynamics or args.schedule not in (None, "robots", "sweep"):
        raise UsageError("error: --distributed runs GBP's robots schedule (no --solver gtsam, --hard-dynamics "
                         "or another --schedule) (see `unigbp-bench solve --help`)")
    spec = graph.spec
    base = spec.solver if spec is not None else GBPSettings()
    comms = spec.comms if spec is not None else CommsSettings()
    try:
        sol, report = solve_distributed(graph, base.replace(max_iters=args.max_iters, tol=args.tol,
                                                            damping=args.damping), comms)
    except GBPDivergence as e:
        print(f"error: {args.spec}: {e}", file=sys.stderr)
        return 1
    print(api.summary(sol))
    print(summary_lines(report))
    if args.out:
        path = api.write_npz(sol, args.out, **npz_arrays(report))
        print(f"  wrote           {path}" + ("" if sol.converged else "  (converged = False)"))
    if not sol.converged:
        print(f"warning: {args.spec}: not converged after {sol.iterations} outer steps (final change "
              f"{sol.final_change:.3g})", file=sys.stderr)
        return 1
    return 0


def _cmd_specs(args) -> int:
    from unigbp_bench.spec import load_spec
    from unigbp_bench.studies import shipped_specs

    for name, path in shipped_specs().items():
        spec = load_spec(path)
        print(f"{name:8s} {spec.name:28s} {spec.mode:9s} {spec.n_robots} robots, N = {spec.horizon}, "
              f"dt = {spec.dt:g}  ({path})")
    return 0


def _cmd_verify(args) -> int:
    from unigbp_bench.studies.verify import run_verify

    return run_verify(ensure_writable(args.out), seeds=args.seeds)


def _cmd_study(args) -> int:
    from unigbp_bench.studies.experiments import STUDIES, run_studies

    if args.name == "comms":
        from unigbp_bench.studies.comms import run_comms

        return run_comms(ensure_writable(args.out), seeds=args.seeds, spec=args.spec, max_robots=args.max_robots)

    names = list(STUDIES) if args.name == "all" else [args.name]
    return run_studies(names, ensure_writable(args.out), seeds=args.seeds, duration=args.duration)


def _cmd_bench(args) -> int:
    from unigbp_bench.studies.bench import run_bench

    return run_bench(ensure_writable(args.out), quick=args.quick)


def _cmd_report(args) -> int:
    from unigbp_bench.studies.report import run_report

    return run_report(ensure_writable(args.out))


def main(argv=None) -> int:
    from unigbp_bench.io import OutputError
    from unigbp_bench.spec import SpecError

    parser = build_parser()
    try:
        args = parser.parse_args(argv)
        if args.command is None:
            parser.print_help()
            return 2
        handler = {"solve": _cmd_solve, "specs": _cmd_specs, "verify": _cmd_verify, "study": _cmd_study,
                   "bench": _cmd_bench, "report": _cmd_report}[args.command]
        return handler(args)
    except (SpecError, UsageError) as e:
        print(str(e), file=sys.stderr)
        return 2
    except OutputError as e:
        print(f"error: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print("interrupted: finished outputs are kept, nothing half-written was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
