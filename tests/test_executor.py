"""The executor: tasks in this process or in worker processes, and the set-up before workers start
(the pool's retries and interrupts are tested with the sweep, tests/studies/test_sweep.py)."""

from unigbp_bench.executor import run_tasks


def test_setup_runs_once_before_worker_processes_and_never_in_process():
    calls = []
    inline = run_tasks(abs, [(-1,), (-2,)], jobs=1, progress=False, setup=lambda: calls.append("inline"))
    assert [o.value for o in inline] == [1, 2] and calls == []
    pooled = run_tasks(abs, [(-3,), (-4,), (5,)], jobs=2, progress=False, setup=lambda: calls.append("pool"))
    assert [o.value for o in pooled] == [3, 4, 5] and calls == ["pool"]
