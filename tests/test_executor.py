"""The executor: tasks in this process or in worker processes, and the set-up before workers start
(the pool's retries and interrupts are tested with the sweep, tests/studies/test_sweep.py)."""

import os
import signal
import threading
import time

import pytest

from unigbp_bench.executor import run_tasks


def test_setup_runs_once_before_worker_processes_and_never_in_process():
    calls = []
    inline = run_tasks(abs, [(-1,), (-2,)], jobs=1, progress=False, setup=lambda: calls.append("inline"))
    assert [o.value for o in inline] == [1, 2] and calls == []
    pooled = run_tasks(abs, [(-3,), (-4,), (5,)], jobs=2, progress=False, setup=lambda: calls.append("pool"))
    assert [o.value for o in pooled] == [3, 4, 5] and calls == ["pool"]


@pytest.mark.parametrize("jobs", [1, 2])
def test_progress_counts_each_task_by_its_own_weight(jobs):
    """``weight`` per task (a batch of studies: each run counts its own control steps): the bar ends at
    their sum, in this process and with workers."""
    import io

    from tqdm import tqdm

    with tqdm(total=3 + 5 + 7, file=io.StringIO()) as bar:
        out = run_tasks(abs, [(-1,), (-2,), (-3,)], jobs=jobs, bar=bar, weight=[3, 5, 7])
        assert [o.value for o in out] == [1, 2, 3] and bar.n == 15


def test_the_workers_start_while_setup_runs():
    """The kept pool's workers are started (importing the tasks' module) before the setup runs, so that
    they start on the core a setup leaves idle."""
    from unigbp_bench import executor

    executor._drop_pool()
    seen = []
    out = run_tasks(abs, [(-1,), (-2,)], jobs=2, progress=False,
                    setup=lambda: seen.append(len(executor._POOL["pool"]._processes)))
    assert [o.value for o in out] == [1, 2] and seen == [2]


def test_the_pool_is_kept_for_the_next_run_and_renewed_when_the_import_path_changes(monkeypatch, tmp_path):
    """The tasks of two runs run in the kept pool's workers (which of them takes a task is the pool's
    choice: compared with its workers, not with the first run's); a changed import path gets new workers."""
    from unigbp_bench import executor

    first = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    pool = executor._POOL["pool"]
    workers = set(pool._processes)
    second = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    assert os.getpid() not in first and first <= workers
    assert executor._POOL["pool"] is pool and second <= workers  # the same worker processes
    monkeypatch.syspath_prepend(str(tmp_path))
    third = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    assert executor._POOL["pool"] is not pool and not third & workers  # new workers, importing from the new path


@pytest.mark.slow
def test_a_worker_killed_while_idle_or_a_pool_from_another_thread_does_not_break_the_next_run(monkeypatch,
                                                                                                tmp_path):
    pids = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    for pid in pids:
        os.kill(pid, signal.SIGKILL)
    time.sleep(0.5)
    after = run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)
    assert all(o.ok for o in after) and not {o.value for o in after} & pids
    monkeypatch.chdir(tmp_path)  # another working folder: new workers, which resolve paths from it
    moved = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    assert not moved & {o.value for o in after}
    out = []
    for _ in range(2):  # a thread's pool is not kept: its workers die with the thread
        t = threading.Thread(target=lambda: out.append(run_tasks(abs, [(-1,), (-2,)], jobs=2, progress=False)))
        t.start()
        t.join()
    assert [[o.value for o in r] for r in out] == [[1, 2], [1, 2]]


def test_warm_runs_in_a_worker_while_setup_runs_here(tmp_path):
    """``warm`` runs in a worker process (it makes a folder there), ``setup`` here, the tasks after."""
    import functools

    from unigbp_bench import executor

    executor._drop_pool()
    calls, made = [], tmp_path / "warm"
    out = run_tasks(os.getpid, [()] * 2, jobs=2, progress=False, setup=lambda: calls.append(made.exists()),
                    warm=functools.partial(os.mkdir, str(made)))
    deadline = time.monotonic() + 10
    while not made.exists() and time.monotonic() < deadline:
        time.sleep(0.05)
    assert made.is_dir() and len(calls) == 1 and all(o.ok and o.value != os.getpid() for o in out)
