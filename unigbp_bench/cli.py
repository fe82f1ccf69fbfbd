"""``unigbp-bench``: the command line, a thin layer over :mod:`unigbp_bench.api`.

Exit codes: 0 success; 1 a result that is not what was asked (GBP did not converge or diverged,
a study claim failed); 2 bad input (spec, option, file), reported on one line without a traceback.
"""

from __future__ import annotations

import os
import sys

from unigbp_bench.cli_parser import UsageError, build_parser
from unigbp_bench.io import ensure_writable, printable
from unigbp_bench.limits import DEFAULT_SEEDS, GIB

__all__ = ["UsageError", "build_parser", "main", "study_names"]


def study_names() -> tuple[str, ...]:
    """The closed-loop studies ``study all`` runs (``unigbp_bench.studies.experiments.STUDIES``), each on the
    shipped spec of its name; imported only when asked, so that ``--help`` loads no study code."""
    from unigbp_bench.studies.experiments import STUDIES

    return tuple(STUDIES)


def _executor_options(args, default_jobs: int | None) -> dict:
    from unigbp_bench.executor import check
    from unigbp_bench.limits import check_jobs

    if args.scheduler and args.executor != "dask":
        raise UsageError("error: --scheduler needs --executor dask")
    check(args.executor)  # before any work
    if args.jobs is not None:
        check_jobs(args.jobs, args.executor, args.scheduler)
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
    for text in args.overrides or ():
        print(printable(f"  --set           {text}"))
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
    from unigbp_bench.io import check_output_file

    check_output_file(path)  # a FIFO, device or folder of that name: refused before the solve
    ensure_writable(Path(path).parent)


def _cmd_init(args) -> int:
    from pathlib import Path

    from unigbp_bench.io import atomic_write_text
    from unigbp_bench.starter import starter_spec

    path = Path(args.file)
    if args.scenario is not None and args.robots < 2:
        raise UsageError(f"error: --robots {args.robots}: a scenario needs at least 2 robots")
    if path.exists() and not args.force:
        raise UsageError(f"error: {path} exists already; choose another FILE or add --force to overwrite it")
    if path.is_dir():
        raise UsageError(f"error: {path} is a folder; give a file name such as {path / 'my.toml'}")
    if args.scenario is not None:
        from unigbp_bench.studies.scenarios import scenario_toml

        atomic_write_text(path, scenario_toml(args.scenario, args.robots, args.formulation))
        print(f"wrote {path} ({args.scenario}, {args.robots} robots, {args.formulation} formulation); next: "
              f"unigbp-bench solve {path}")
        return 0
    atomic_write_text(path, starter_spec(args.mode, name=path.stem or None, file=path.name))
    print(printable(f"wrote {path} ({args.mode} mode, commented); next: unigbp-bench solve {path} --plot "
                    f"{path.with_suffix('.png')}"))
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


#: ``study comms`` and ``study team``: the largest team of their team-size sweep without ``--max-robots``.
MAX_ROBOTS = 32


def _refuse_misplaced_study_options(args) -> None:
    """One line for an option that the studies named would not read (instead of running without it)."""
    team, comms = args.name == ["team"], args.name == ["comms"]
    if ("comms" in args.name or "team" in args.name) and not (team or comms):
        raise UsageError("error: study comms and study team run on their own (their own sweeps); give one alone")
    given = {"--iters": args.iters is not None, "--exchanges": args.exchanges is not None,
             "--formulation": args.formulation is not None,
             "--failures": args.failures, "--radii": args.radii, "--scenario": args.scenario is not None,
             "--max-robots": args.max_robots is not None, "--spec": args.spec is not None}
    for flags, studies, ok in ((("--iters", "--exchanges", "--formulation", "--failures", "--radii", "--scenario"),
                                "study team", team),
                               (("--max-robots",), "study team and study comms", team or comms),
                               (("--spec",), "study comms", comms)):
        wrong = [f for f in flags if given[f]]
        if wrong and not ok:
            raise UsageError(f"error: {', '.join(wrong)} {'is' if len(wrong) == 1 else 'are'} for {studies} alone "
                             "(see `unigbp-bench study --help`)")
    if team and args.carry != "past":
        raise UsageError("error: study team takes no --carry (its controllers carry the message from the past)")
    if team and (args.failures or args.radii) and args.max_robots is not None:
        raise UsageError("error: --failures and --radii run their table's team (21 and 30 robots); --max-robots "
                         "is for the team-size sweep")
    for text in args.overrides or ():
        if team and text.split("=", 1)[0].strip().startswith("comms"):
            raise UsageError(f"error: --set {text}: study team sets the network itself (gamma 0, comms radius 20 m; "
                             "--failures sweeps gamma, --radii the radius)")


def _study_team(args) -> int:
    """``study team`` (or its ``--failures`` / ``--radii`` sweep): the specs, ``--set`` and ``--duration``
    checked on the smallest team before anything is written."""
    from unigbp_bench.limits import MAX_INNER_ITERS, check_duration
    from unigbp_bench.studies.scenarios import scenario_spec
    from unigbp_bench.studies.team import EXCHANGES, ITERS, PUBLISHED, run_failures, run_radii, run_team, sizes_up_to

    if args.failures and args.radii:
        raise UsageError("error: study team takes --failures or --radii, not both (run them one after the other)")
    if args.exchanges is not None and args.exchanges > MAX_INNER_ITERS:
        raise UsageError(f"error: --exchanges: at most {MAX_INNER_ITERS} per outer step, got {args.exchanges} "
                         "(each outer step repeats them)")
    overrides = tuple(args.overrides or ())
    common = dict(seeds=args.seeds or DEFAULT_SEEDS["comms"], duration=args.duration, iters=args.iters or ITERS,
                  exchanges=args.exchanges or EXCHANGES, overrides=overrides, **_executor_options(args, None))
    if args.failures or args.radii:
        table = PUBLISHED["table2" if args.failures else "table1"]
        formulation = args.formulation or "gbpplanner"
        spec = scenario_spec(args.scenario or table["scenario"], table["robots"], formulation, overrides)
    else:
        max_robots, formulation = args.max_robots or MAX_ROBOTS, args.formulation or "paper"
        spec = scenario_spec(args.scenario or "circle-swap", sizes_up_to(max_robots)[0], formulation, overrides)
    if args.duration is not None:
        check_duration(spec, args.duration)
    out = ensure_writable(args.out)
    if args.failures or args.radii:
        return (run_failures if args.failures else run_radii)(out, scenario=args.scenario, formulation=formulation,
                                                              **common)
    return run_team(out, max_robots=max_robots, scenario=args.scenario or "circle-swap", formulation=formulation,
                    **common)


def _cmd_study(args) -> int:
    from unigbp_bench.limits import check_duration, check_study
    from unigbp_bench.spec import find_spec

    _refuse_misplaced_study_options(args)
    if args.name == ["comms"]:
        from unigbp_bench.limits import check_comms_robots
        from unigbp_bench.studies.comms import run_comms

        ignored = [flag for flag, given in (("--set", args.overrides), ("--duration", args.duration is not None),
                                            ("--carry", args.carry != "past")) if given]
        if ignored:
            raise UsageError(f"error: study comms takes no {', '.join(ignored)} (it builds its own specs; give a "
                             "spec file with --spec instead)")
        serial = [flag for flag, given in (("--jobs", args.jobs is not None), ("--executor", args.executor != "local"),
                                           ("--scheduler", args.scheduler is not None)) if given]
        if serial:
            raise UsageError(f"error: study comms takes no {', '.join(serial)} (its runs are one process; study "
                             "team runs its sizes and seeds in parallel)")
        max_robots = check_comms_robots(args.max_robots or MAX_ROBOTS)
        return run_comms(ensure_writable(args.out), seeds=args.seeds or DEFAULT_SEEDS["comms"], spec=args.spec,
                         max_robots=max_robots)
    if args.name == ["team"]:
        return _study_team(args)
    # a shipped study runs the shipped spec of its own name (studies.experiments.STUDIES, tested), whatever the
    # working folder holds; every spec, --set and --duration is checked before any study runs
    from unigbp_bench.studies.experiments import run_studies, study_config

    names = [n for name in args.name for n in (list(study_names()) if name == "all" else [name])]
    options = _executor_options(args, None)
    folders: dict[str, str] = {}
    for n in names:
        path = find_spec(n)
        folder, cfg, spec = study_config(n, args.overrides or ())
        if folder in folders:
            raise UsageError(printable(f"error: study {folders[folder]} and {n} would both write {args.out}/{folder}/ "
                                       "(one folder per spec file stem); rename one or run them with different --out"))
        folders[folder] = n
        if args.duration is not None:
            check_duration(spec, args.duration)
        check_study(spec, cfg["settings"], jobs=options["jobs"])
        print(printable(f"{n}: spec file {path}"))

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
    from unigbp_bench.executor import ExecutorError, interrupted
    from unigbp_bench.io import OutputError
    from unigbp_bench.limits import LimitError
    from unigbp_bench.spec import SpecError

    for stream in (sys.stdout, sys.stderr):  # an ascii or latin-1 stdout gets \u00b1 for a character it lacks
        try:
            stream.reconfigure(errors="backslashreplace")
        except (AttributeError, ValueError):  # not a text stream of the io module (a test's capture)
            pass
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
    except Exception as e:  # a Ctrl-C inside a compiled kernel (SystemError caused by it); anything else: a bug
        if not interrupted(e):
            raise
        print("interrupted: finished outputs are kept, nothing half-written was left", file=sys.stderr)
        return 130
    except KeyboardInterrupt:
        print("interrupted: finished outputs are kept, nothing half-written was left", file=sys.stderr)
        return 130


if __name__ == "__main__":
    sys.exit(main())
