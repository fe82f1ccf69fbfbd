"""The executor: tasks in this process or in worker processes, and the set-up before workers start
(the pool's retries and interrupts are tested with the sweep, tests/studies/test_sweep.py)."""

import os

from unigbp_bench.executor import run_tasks


def test_setup_runs_once_before_worker_processes_and_never_in_process():
    calls = []
    inline = run_tasks(abs, [(-1,), (-2,)], jobs=1, progress=False, setup=lambda: calls.append("inline"))
    assert [o.value for o in inline] == [1, 2] and calls == []
    pooled = run_tasks(abs, [(-3,), (-4,), (5,)], jobs=2, progress=False, setup=lambda: calls.append("pool"))
    assert [o.value for o in pooled] == [3, 4, 5] and calls == ["pool"]


def test_the_pool_is_kept_for_the_next_run_and_renewed_when_the_import_path_changes(monkeypatch, tmp_path):
    first = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    second = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    assert os.getpid() not in first and second <= first  # the same worker processes
    monkeypatch.syspath_prepend(str(tmp_path))
    third = {o.value for o in run_tasks(os.getpid, [()] * 4, jobs=2, progress=False)}
    assert not third & first  # new workers, which import from the new path
