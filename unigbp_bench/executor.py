"""Independent tasks on one machine or many: in this process, a local process pool, or Dask.

``run_tasks(fn, tasks, ...)`` calls ``fn(*args)`` for every ``args`` of ``tasks`` and returns one
:class:`Outcome` per task, in the order given. A task that raises is retried ``retries`` times, then
reported as failed (its error as text), never dropped. A tqdm progress bar counts finished tasks.

Executors:

* ``"local"`` with ``jobs=1``: in this process, one task after the other (no pickling);
* ``"local"`` with ``jobs > 1``: a pool of ``jobs`` worker processes (``spawn``: no state leaks
  from the parent, the same on Linux and macOS), kept for the next ``run_tasks`` of this process
  (a report's stages share two workers instead of starting two each: a start imports the package
  and loads the compiled kernels) and ended at exit, on an interrupt or when a worker died;
* ``"dask"``: a ``dask.distributed`` ``LocalCluster`` of ``jobs`` single-threaded worker processes,
  or, with ``scheduler="tcp://host:8786"``, an existing cluster (dask-jobqueue on SLURM/PBS, or
  ``dask scheduler`` / ``dask worker`` started by hand). Needs the optional extra ``[cluster]``.

Tasks must be importable functions with picklable arguments and results; results are usually also
written by the task itself (see :mod:`unigbp_bench.studies.sweep`), so a killed run loses nothing
that finished.
"""

from __future__ import annotations

import importlib
import os
from collections.abc import Callable, Sequence
from dataclasses import dataclass
from typing import Any

from tqdm import tqdm

from unigbp_bench.io import printable

EXECUTORS = ("local", "dask")


class ExecutorError(RuntimeError):
    """An executor cannot be used (missing extra, unreachable scheduler): one line for the user."""


@dataclass
class Outcome:
    """The result of one task: ``value`` when it succeeded, else ``error`` (type and message)."""

    index: int
    value: Any = None
    error: str | None = None
    attempts: int = 1

    @property
    def ok(self) -> bool:
        return self.error is None


def default_jobs() -> int:
    """The cores this process may use."""
    try:
        return len(os.sched_getaffinity(0))
    except AttributeError:  # macOS, Windows
        return os.cpu_count() or 1


def interrupted(e: BaseException) -> bool:
    """Whether ``e`` is, or was caused by, a Ctrl-C: a compiled (numba) kernel interrupted by SIGINT
    surfaces as ``SystemError: CPUDispatcher(...) returned a result with an exception set`` whose cause
    is the KeyboardInterrupt."""
    seen = set()
    while e is not None and id(e) not in seen:
        if isinstance(e, KeyboardInterrupt):
            return True
        seen.add(id(e))
        e = e.__cause__ or e.__context__
    return False


def _describe(e: BaseException) -> str:
    text = f"{type(e).__name__}: {e}"
    return text.replace("\r", "\\r").replace("\n", " ")


def check(executor: str) -> None:
    """Refuse an unknown executor, or Dask when the extra is not installed, before any work.

    Raises
    ------
    ExecutorError
        One line naming the extra to install.
    """
    if executor not in EXECUTORS:
        raise ExecutorError(f"executor must be one of {', '.join(EXECUTORS)}, got {executor!r}")
    if executor == "dask":
        try:
            import dask.distributed  # noqa: F401
        except ImportError:
            raise ExecutorError('--executor dask needs the optional extra: pip install "unigbp_bench[cluster]"') \
                from None


def run_tasks(fn: Callable, tasks: Sequence[tuple], *, executor: str = "local", jobs: int | None = None,
              scheduler: str | None = None, retries: int = 1, desc: str = "tasks", progress: bool = True,
              bar: tqdm | None = None, weight: int | Sequence[int] = 1, inline_progress: bool = False,
              setup: Callable[[], object] | None = None, warm: Callable[[], object] | None = None) -> list[Outcome]:
    """Run ``fn(*args)`` for each ``args`` in ``tasks``; see the module docstring.

    Parameters
    ----------
    fn : callable
        A module-level function (it is pickled by reference for worker processes).
    tasks : sequence of tuple
        The positional arguments of each call.
    executor : {"local", "dask"}
    jobs : int, optional
        Worker processes (default: every core); for ``"local"``, 1 runs the tasks in this process.
    scheduler : str, optional
        ``"dask"`` only: the address of an existing scheduler.
    retries : int
        Extra attempts of a task that raised.
    desc, progress : str, bool
        The progress bar's label; False hides it.
    bar : tqdm, optional
        Count progress on this bar instead of a new one.
    weight : int or sequence of int
        Progress units per finished task (e.g. its control steps): one for all, or one per task.
    inline_progress : bool
        In-process only: call ``fn(*args, progress=bar)`` so ``fn`` advances ``bar`` itself (finer
        than one step per task).
    setup : callable, optional
        Called once in this process before worker processes on this machine start (not when the tasks
        run in this process, nor for a remote Dask scheduler): e.g. compiling the kernels every worker
        would otherwise compile at the same time.
    warm : callable, optional
        A module-level function one worker process runs while ``setup`` runs here (local pools only):
        a part of the setup's work that the setup needs last (e.g. the chain kernels).

    Returns
    -------
    list of Outcome
        One per task, in the order of ``tasks``.
    """
    check(executor)
    weight = [weight] * len(tasks) if isinstance(weight, int) else [int(w) for w in weight]
    own = bar is None
    if own:
        bar = tqdm(total=sum(weight), desc=printable(desc), unit="task" if set(weight) <= {1} else "step",
                   disable=not progress, mininterval=0.5)
    try:
        if in_process(executor, jobs, len(tasks)):
            return _run_inline(fn, tasks, retries, bar, weight, inline_progress)
        jobs = default_jobs() if jobs is None else jobs
        if setup is not None and (executor == "local" or scheduler is None):  # workers on this machine
            if executor == "local":
                _warm_pool(jobs, fn.__module__, warm)
            setup()
        if executor == "dask":
            return _run_dask(fn, tasks, jobs, scheduler, retries, bar, weight)
        return _run_pool(fn, tasks, jobs, retries, bar, weight)
    finally:
        if own:
            bar.close()


def in_process(executor: str, jobs: int | None, n_tasks: int) -> bool:
    """Whether :func:`run_tasks` with these arguments runs its ``n_tasks`` tasks in this process."""
    return executor == "local" and ((default_jobs() if jobs is None else jobs) <= 1 or n_tasks <= 1)


def _run_inline(fn, tasks, retries, bar, weight, inline_progress) -> list[Outcome]:
    out = []
    for i, args in enumerate(tasks):
        for attempt in range(1, retries + 2):
            try:
                value = fn(*args, progress=bar) if inline_progress else fn(*args)
                out.append(Outcome(i, value=value, attempts=attempt))
                break
            except Exception as e:  # a task's failure is a result, reported in the table
                if interrupted(e):  # Ctrl-C inside a compiled kernel: stop, do not retry
                    raise KeyboardInterrupt from None
                if attempt == retries + 1:
                    out.append(Outcome(i, error=_describe(e), attempts=attempt))
        if not (inline_progress and out[-1].ok):
            bar.update(weight[i])
    return out


#: the kept pool of this process: {"pool": ProcessPoolExecutor, "key": what its workers started with (see
#: ``_pool``), "atexit": whether ``_drop_pool`` is registered}
_POOL: dict = {}


def _pool(jobs: int):
    """The kept process pool of ``jobs`` workers: a new one when there is none, when it has another
    size, when the import path, working folder or environment changed since its workers started (they
    import the tasks' modules and resolve relative paths with them) or when a worker died; workers
    start when tasks need them. Called from another thread than the main one: a pool not kept."""
    import atexit
    import sys
    import threading

    key = (jobs, tuple(sys.path), os.getcwd(), hash(frozenset(os.environ.items())))
    if threading.current_thread() is not threading.main_thread():
        # a worker dies with the thread that started it (PR_SET_PDEATHSIG): keep only the main thread's
        return _new_pool(jobs)
    kept = _POOL.get("pool")
    if kept is not None and (_POOL["key"] != key or getattr(kept, "_broken", False) or not all(
            w.is_alive() for w in (getattr(kept, "_processes", None) or {}).values())):
        _drop_pool()
        kept = None
    if kept is None:
        if not _POOL.get("atexit"):
            atexit.register(_drop_pool)
            _POOL["atexit"] = True
        kept = _new_pool(jobs)
        _POOL.update(pool=kept, key=key)
    return kept


def _warm_pool(jobs: int, module: str, warm: Callable | None) -> None:
    """Start the kept pool's workers now, each importing ``module`` (the tasks' own), the first also
    running ``warm``, so that they start while this process runs a setup (seconds of imports each, on
    a core the setup leaves idle). The main thread only: another thread's pool is not kept."""
    import threading

    if threading.current_thread() is threading.main_thread():
        pool = _pool(jobs)
        calls = ([(warm,)] if warm is not None else []) + [(importlib.import_module, module)] * jobs
        for call in calls[:jobs]:
            pool.submit(*call)


def _new_pool(jobs: int):
    import multiprocessing
    from concurrent.futures import ProcessPoolExecutor

    return ProcessPoolExecutor(max_workers=jobs, mp_context=multiprocessing.get_context("spawn"),
                               initializer=_worker_start, initargs=(os.getpid(),))


if hasattr(os, "register_at_fork"):  # a forked child has none of the parent's pool threads
    os.register_at_fork(after_in_child=_POOL.clear)


def _drop_pool() -> None:
    """End the kept pool's workers (at exit, or before a new pool replaces it)."""
    pool = _POOL.pop("pool", None)
    if pool is not None:
        pool.shutdown(wait=True, cancel_futures=True)


def _run_pool(fn, tasks, jobs, retries, bar, weight) -> list[Outcome]:
    from concurrent.futures import FIRST_COMPLETED, wait

    results: dict[int, Outcome] = {}
    attempts = dict.fromkeys(range(len(tasks)), 0)
    pool = _pool(jobs)
    try:
        def submit(i):
            attempts[i] += 1
            return pool.submit(fn, *tasks[i])

        pending = {submit(i): i for i in range(len(tasks))}
        try:
            while pending:
                done, _ = wait(pending, return_when=FIRST_COMPLETED)
                for fut in done:
                    i = pending.pop(fut)
                    e = fut.exception()
                    if e is not None and interrupted(e):
                        raise KeyboardInterrupt
                    if e is None:
                        results[i] = Outcome(i, value=fut.result(), attempts=attempts[i])
                    elif attempts[i] <= retries and not _pool_broken(e):
                        pending[submit(i)] = i
                        continue
                    else:
                        results[i] = Outcome(i, error=_describe(e), attempts=attempts[i])
                    bar.update(weight[i])
        except BaseException:  # Ctrl-C: do not wait for the queue (finished tasks wrote their results)
            _POOL.pop("pool", None)
            _stop(pool)
            raise
    finally:
        if getattr(pool, "_broken", False) and _POOL.get("pool") is pool:  # a worker died: a new pool next time
            _POOL.pop("pool")
        if _POOL.get("pool") is not pool:  # not kept (broken, or started from another thread)
            pool.shutdown(wait=True, cancel_futures=True)
    return [results[i] for i in range(len(tasks))]


def _stop(pool) -> None:
    """Stop a process pool now: cancel what is queued and end the workers (the running tasks too),
    so that nothing is computed or written after a Ctrl-C."""
    workers = list((getattr(pool, "_processes", None) or {}).values())  # the stdlib keeps no public list
    pool.shutdown(wait=False, cancel_futures=True)
    for w in workers:
        if w.is_alive():
            w.terminate()
    for w in workers:
        w.join(timeout=5)


def _worker_start(parent: int) -> None:
    """A pool worker's initializer: it dies with its parent (Linux: ``PR_SET_PDEATHSIG``), so a
    parent killed by SIGKILL leaves no worker behind, still computing and writing entries."""
    import signal

    try:
        import ctypes

        libc = ctypes.CDLL(None, use_errno=True)
        libc.prctl(1, int(signal.SIGKILL))  # PR_SET_PDEATHSIG = 1
    except (OSError, AttributeError):
        pass
    if os.getppid() != parent:  # the parent died before the call above
        os._exit(1)


def _pool_broken(e: BaseException) -> bool:
    from concurrent.futures.process import BrokenProcessPool

    return isinstance(e, BrokenProcessPool)


def _run_dask(fn, tasks, jobs, scheduler, retries, bar, weight) -> list[Outcome]:
    import logging
    import uuid

    from dask.distributed import Client, LocalCluster, as_completed

    cluster = None
    try:
        if scheduler:
            client = Client(scheduler, timeout="20s")
        else:
            cluster = LocalCluster(n_workers=jobs, threads_per_worker=1, processes=True, dashboard_address=":0",
                                   silence_logs=logging.ERROR)
            client = Client(cluster)
    except (OSError, TimeoutError, ValueError) as e:
        where = f"scheduler {scheduler}" if scheduler else "a local Dask cluster"
        raise ExecutorError(f"cannot connect to {where}: {_describe(e)}") from None
    try:
        run = uuid.uuid4().hex[:8]
        futures = [client.submit(fn, *args, key=f"{getattr(fn, '__name__', 'task')}-{run}-{i}", retries=retries,
                                 pure=False) for i, args in enumerate(tasks)]
        index = {f.key: i for i, f in enumerate(futures)}
        results: dict[int, Outcome] = {}
        for fut in as_completed(futures):
            i = index[fut.key]
            if fut.status == "error":
                results[i] = Outcome(i, error=_describe(fut.exception()), attempts=retries + 1)
            else:
                results[i] = Outcome(i, value=fut.result())
            bar.update(weight[i])
        return [results[i] for i in range(len(tasks))]
    finally:
        client.close()
        if cluster is not None:
            cluster.close()
