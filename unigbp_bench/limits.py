"""Size limits, checked before any work: a problem that cannot fit is refused in milliseconds.

Everything here reads only the :class:`~unigbp_bench.spec.Spec` (no graph is built), so a horizon of
1e6 steps or 10000 robots is refused before memory is touched. The limits (the README's "Limits"
paragraph lists the same values):

* memory: :func:`estimate` of the peak a solve needs, against a budget (``--max-memory`` GiB; by
  default the memory available when the command starts, :func:`default_budget`);
* GTSAM marginal covariances: ``gtsam.Marginals`` walks the Bayes tree recursively, one C++ stack
  frame per variable on a chain, and crashes the process (SIGSEGV) past the stack; such graphs are
  refused up front (:func:`gtsam_marginal_limit`) with what to do instead;
* ``--seeds`` at most :data:`MAX_SEEDS`, a closed-loop ``--duration`` of 1 to :data:`MAX_STUDY_STEPS`
  control steps;
* ``comms.internal_iters`` and ``comms.external_iters`` at most :data:`MAX_INNER_ITERS` each (every outer
  step repeats them);
* dynamics whose discrete matrix grows a state by more than :data:`MAX_GROWTH` over the window;
* ``--jobs`` at most :data:`MAX_JOBS_PER_CORE` workers per core (a local pool or a local Dask cluster
  starts them all), :data:`MAX_JOBS` with a remote scheduler;
* a sweep of at most :data:`MAX_SWEEP_TASKS` tasks; ``study comms --max-robots`` at most
  :data:`MAX_COMMS_ROBOTS`;
* ``sweep`` and ``study`` check every spec they will run with :func:`check_solve` (``study``: its
  receding window) before the first task starts, with the budget shared by the workers.
"""

from __future__ import annotations

import os
import resource
from dataclasses import dataclass

from unigbp_bench.spec import Spec

GIB = 1024 ** 3
MAX_SEEDS = 1000  # verify / study: noise seeds or random specs per mode
#: ``--seeds`` when not given, per command: verify's random specs per mode, a study's noise seeds (the comms
#: study's, whose sweeps are longer), a sweep's seeds per grid point
DEFAULT_SEEDS = {"verify": 2, "study": 5, "comms": 2, "sweep": 1}
MAX_STUDY_STEPS = 36_000  # closed-loop control steps (one hour at dt = 0.1 s)

#: Peak memory per float of 8 * sum_f (D_f^2 + D_f) bytes (D_f: the factor's total variable dimension),
#: plus a per-variable overhead of the Python graph: upper bounds of the peak (resource.ru_maxrss) over
#: that size across small and large solves, so that the estimate errs on the side of refusing.
BYTES_PER_FLOAT = {"gbp": 8 * 11, "gtsam": 8 * 10}
BYTES_PER_VARIABLE = 600

#: Variables one gtsam.Marginals recursion may hold per 8 MiB of stack: its recursion depth grows with the
#: chain's length, and this is half the length at which a 1-robot chain overflows an 8 MiB stack.
GTSAM_MARGINAL_VARIABLES_PER_8MIB = 80_000

MAX_INNER_ITERS = 1000  # comms.internal_iters / external_iters: chain passes or exchanges per outer step
MAX_GROWTH_DECADES = 100  # log10 of MAX_GROWTH
MAX_GROWTH = 10.0 ** MAX_GROWTH_DECADES  # the most ||A_d||_2^N may be: beyond it a window's numbers are not float64's
MAX_JOBS_PER_CORE = 4  # --jobs on this machine: each worker is a process of a few hundred MB
MAX_JOBS = 4096  # --jobs with a remote Dask scheduler
MAX_SWEEP_TASKS = 100_000  # grid points x seeds of one sweep
MAX_COMMS_ROBOTS = 1024  # the largest team of `study comms`


class LimitError(ValueError):
    """A request is larger than a documented limit. ``str(err)`` is the one-line message."""


@dataclass(frozen=True)
class Estimate:
    """The size of the graph a spec compiles to, and the memory a solve needs.

    Attributes
    ----------
    variables : int
        V, variables (x, u and, in planning mode, r).
    factors : int
        F, factors, collision hinges included.
    floats : int
        sum_f (D_f^2 + D_f), D_f the sum of the dimensions of factor f's variables: the size of the
        joint each factor eliminates, which the message arrays scale with.
    bytes : int
        Estimated peak memory of the solve (B).
    """

    variables: int
    factors: int
    floats: int
    bytes: int

    @property
    def gib(self) -> float:
        return self.bytes / GIB


def estimate(spec: Spec, solver: str = "gbp", horizon: int | None = None) -> Estimate:
    """Estimate the graph size and the peak memory of solving ``spec`` (one window).

    Parameters
    ----------
    spec : Spec
    solver : {"gbp", "gtsam", "gtsam-ir"}
    horizon : int, optional
        N (default: the spec's ``time.horizon``).

    Returns
    -------
    Estimate
        Closed-form counts (the same as :func:`~unigbp_bench.graph.compile_spec` builds) and the
        calibrated byte estimate (see :data:`BYTES_PER_FLOAT`).
    """
    N = spec.horizon if horizon is None else int(horizon)
    R, n, m = spec.n_robots, spec.n, spec.m
    planning = spec.mode == "planning"
    # (count, D): start, dynamics (x_k, u_k, x_k+1), effort, tracking or (reference prior, plan tracking)
    groups = [(R, n), (R * N, 2 * n + m), (R * N, m)]
    groups += [(R * (N + 1), n), (R * (N + 1), 2 * n)] if planning else [(R * (N + 1), n)]
    if spec.collisions and R > 1:
        groups.append((R * (R - 1) // 2 * N, 2 * n))
    variables = R * (N + 1) * (2 if planning else 1) + R * N
    factors = sum(c for c, _ in groups)
    floats = sum(c * (D * D + D) for c, D in groups)
    per_float = BYTES_PER_FLOAT.get(solver.split("-")[0], max(BYTES_PER_FLOAT.values()))
    return Estimate(variables, factors, floats, per_float * floats + BYTES_PER_VARIABLE * variables)


def default_budget() -> int:
    """The default memory budget (B): MemAvailable of /proc/meminfo, else half the physical memory."""
    try:
        with open("/proc/meminfo") as f:
            for line in f:
                if line.startswith("MemAvailable:"):
                    return int(line.split()[1]) * 1024
    except (OSError, ValueError, IndexError):
        pass
    try:
        return os.sysconf("SC_PHYS_PAGES") * os.sysconf("SC_PAGE_SIZE") // 2
    except (ValueError, OSError, AttributeError):
        return 4 * GIB


def gtsam_marginal_limit() -> int | None:
    """The most variables :func:`check_solve` lets ``gtsam.Marginals`` handle (None: no limit).

    Scales with the stack limit of the process (``ulimit -s``); unlimited stack, no limit.
    """
    soft, _ = resource.getrlimit(resource.RLIMIT_STACK)
    if soft == resource.RLIM_INFINITY:
        return None
    return int(GTSAM_MARGINAL_VARIABLES_PER_8MIB * soft / (8 * 1024 ** 2))


def check_solve(spec: Spec, solver: str = "gbp", covariances: bool = True, budget: int | None = None,
                horizon: int | None = None) -> Estimate:
    """Refuse a solve that cannot finish, before the graph is built.

    Parameters
    ----------
    spec : Spec
    solver : {"gbp", "gtsam", "gtsam-ir"}
    covariances : bool
        Whether marginal covariances will be computed (GTSAM: ``gtsam.Marginals``).
    budget : int, optional
        Memory budget (B); default :func:`default_budget`.
    horizon : int, optional
        The window's N (default: the spec's ``time.horizon``; a study's receding window is shorter).

    Returns
    -------
    Estimate

    Raises
    ------
    LimitError
        "needs about X GiB" over the budget, a GTSAM marginal computation that would overflow the
        stack, ``comms`` iterations over :data:`MAX_INNER_ITERS`, or dynamics growing past
        :data:`MAX_GROWTH` over the window (one line each, saying what to do).
    """
    for key in ("internal_iters", "external_iters"):
        if getattr(spec.comms, key) > MAX_INNER_ITERS:
            raise LimitError(f"error: {spec.source}: comms.{key}: at most {MAX_INNER_ITERS} per outer step, got "
                             f"{getattr(spec.comms, key)} (each outer step repeats them)")
    N = spec.horizon if horizon is None else int(horizon)
    est = estimate(spec, solver, horizon=N)
    budget = default_budget() if budget is None else int(budget)
    if est.bytes > budget:
        raise LimitError(
            f"error: {spec.source}: needs about {est.gib:.3g} GiB ({est.variables} variables, {est.factors} "
            f"factors), more than the {budget / GIB:.3g} GiB budget; shorten time.horizon, use fewer robots or "
            "states, or raise --max-memory")
    limit = gtsam_marginal_limit()
    if solver.startswith("gtsam") and covariances and limit is not None and est.variables > limit:
        raise LimitError(
            f"error: {spec.source}: {est.variables} variables is more than the {limit} whose covariances "
            "gtsam.Marginals computes within this process's stack (it recurses once per variable); "
            "use --no-covariances, --solver gbp, or a larger `ulimit -s`")
    check_growth(spec, N)
    return est


def check_duration(spec: Spec, duration: float) -> int:
    """The control steps K = round(duration / dt) of a closed-loop run, refused outside 1..MAX_STUDY_STEPS.

    Parameters
    ----------
    spec : Spec
        The study's spec (its ``time.dt``, s).
    duration : float
        Closed-loop length (s).

    Returns
    -------
    int
        K.
    """
    steps = duration / spec.dt
    if not steps < MAX_STUDY_STEPS + 0.5:
        raise LimitError(f"error: --duration: {duration:g} s is {steps:.3g} control steps at dt = {spec.dt:g} s "
                         f"({spec.name}); at most {MAX_STUDY_STEPS} ({MAX_STUDY_STEPS * spec.dt:g} s)")
    if round(steps) < 1:
        raise LimitError(f"error: --duration: {duration:g} s is less than one control step of {spec.dt:g} s "
                         f"({spec.name}); give at least {spec.dt:g}")
    return int(round(steps))


def check_growth(spec: Spec, horizon: int) -> float:
    """Refuse dynamics whose discrete matrix A_d = I + dt A grows a state past :data:`MAX_GROWTH` in a window.

    The growth is that of the eigenvalues, rho(A_d)^N (rho: the spectral radius): a double integrator
    (rho = 1) grows only polynomially and is never refused.

    Parameters
    ----------
    spec : Spec
    horizon : int
        N, the window's steps.

    Returns
    -------
    float
        log10 of rho(A_d)^N.
    """
    import numpy as np

    with np.errstate(all="ignore"):
        finite = bool(np.all(np.isfinite(spec.A_d)))
        rho = float(np.max(np.abs(np.linalg.eigvals(spec.A_d)))) if finite else float("inf")
    decades = horizon * float(np.log10(max(rho, 1.0))) if np.isfinite(rho) else float("inf")
    if not decades <= MAX_GROWTH_DECADES:
        raise LimitError(f"error: {spec.source}: model.A: I + dt A has an eigenvalue of magnitude {rho:.3g}, so a "
                         f"state grows by 10^{decades:.3g} over the {horizon}-step window, beyond the "
                         f"10^{MAX_GROWTH_DECADES} that float64 solves meaningfully; check model.A and time.dt")
    return decades


def check_jobs(jobs: int, executor: str = "local", scheduler: str | None = None) -> int:
    """Refuse ``--jobs`` above :data:`MAX_JOBS_PER_CORE` per core of this machine (a local pool or a local
    Dask cluster starts that many processes), or above :data:`MAX_JOBS` with a remote scheduler."""
    from unigbp_bench.executor import default_jobs

    if executor == "dask" and scheduler:
        most, where = MAX_JOBS, "with a remote scheduler"
    else:
        most, where = MAX_JOBS_PER_CORE * default_jobs(), f"({MAX_JOBS_PER_CORE} per core of this machine's " \
            f"{default_jobs()}; each worker is a process)"
    if jobs > most:
        raise LimitError(f"error: --jobs: at most {most} {where}, got {jobs}")
    return jobs


def check_sweep_size(points: int, seeds: int) -> int:
    """Refuse a sweep of more than :data:`MAX_SWEEP_TASKS` tasks (grid points x seeds) before it is planned."""
    if points * seeds > MAX_SWEEP_TASKS:
        raise LimitError(f"error: --grid: {points} grid points x {seeds} seeds = {points * seeds} tasks, more than "
                         f"the {MAX_SWEEP_TASKS} a sweep runs; sweep fewer values")
    return points * seeds


def check_comms_robots(max_robots: int) -> int:
    """Refuse ``study comms --max-robots`` above :data:`MAX_COMMS_ROBOTS`."""
    if max_robots > MAX_COMMS_ROBOTS:
        raise LimitError(f"error: --max-robots: at most {MAX_COMMS_ROBOTS}, got {max_robots}")
    return max_robots


def check_study(spec: Spec, settings, jobs: int | None = None, budget: int | None = None) -> Estimate:
    """:func:`check_solve` of a closed-loop study's window, with the budget shared by ``jobs`` workers.

    Parameters
    ----------
    spec : Spec
    settings : LoopSettings
        Its ``policy`` (``"receding"``: a window of ``window`` steps; ``"full"``: the whole run).
    jobs : int, optional
        Worker processes that each solve such a window at once (default: every core).
    budget : int, optional
        Memory budget of the machine (B); default :func:`default_budget`.
    """
    from unigbp_bench.executor import default_jobs

    steps = int(round(spec.duration / spec.dt))
    window = settings.window if settings.policy == "receding" else steps
    budget = default_budget() if budget is None else int(budget)
    workers = max(1, default_jobs() if jobs is None else jobs)
    return check_solve(spec, "gbp", covariances=False, budget=budget // workers, horizon=window)
