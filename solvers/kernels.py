"""The engine's compiled kernels (numba: :mod:`.chain`, :mod:`.linalg`, and the hinge's in
:mod:`unigbp_bench.hinge`): which have no on-disk cache yet, and a one-line notice before the first use
compiles them.

numba compiles a kernel on its first call with given argument types and caches the machine code beside
the module (``__pycache__``); a fresh installation compiles every kernel it uses once, which takes seconds,
and every later process loads them. The notice tells a person
at a terminal why the first command waits; it says nothing when stderr is not a terminal (logs, CI).
"""

from __future__ import annotations

import os
import sys
import time

import numpy as np
from numba.core.registry import CPUDispatcher

from unigbp_bench import hinge
from unigbp_bench.solvers import chain, linalg

_announced = False


def uncompiled() -> list[str]:
    """Names of the compiled kernels with no on-disk cache index yet (numba compiles them on first use)."""
    out = []
    for module in (chain, linalg, hinge):
        for name, obj in vars(module).items():
            if not isinstance(obj, CPUDispatcher) or obj.py_func.__module__ != module.__name__:
                continue
            index = getattr(getattr(getattr(obj, "_cache", None), "_cache_file", None), "_index_path", None)
            if index is not None and not os.path.exists(index):
                out.append(f"{module.__name__.rsplit('.', 1)[-1]}.{name}")
    return sorted(out)


def announce_compile(stream=None) -> bool:
    """Once per process: when some kernels are not compiled yet and ``stream`` (default stderr) is a
    terminal, say that the first use compiles them. Returns whether it printed."""
    global _announced
    if _announced:
        return False
    _announced = True
    stream = sys.stderr if stream is None else stream
    missing = uncompiled()
    if not missing or not getattr(stream, "isatty", lambda: False)():
        return False
    print(f"compiling the GBP engine's kernels (numba, {len(missing)} functions): once per installation, "
          "about 15 s; later runs load them", file=stream, flush=True)
    return True


def compile_kernels() -> float:
    """Compile the kernels that have no on-disk cache yet, once, in this process: a tiny two-robot
    window with collision hinges solved by each schedule (sweep, cluster with its coordinate steps, flood),
    and the scatter-adds of the distributed schedule's later exchange rounds.
    Worker processes started afterwards load the kernels instead of each compiling them at the same
    time. Returns the seconds it took (0 when every kernel was cached)."""
    if not uncompiled():
        return 0.0
    from unigbp_bench.graph import compile_spec
    from unigbp_bench.solvers.gbp import GBP
    from unigbp_bench.spec import parse_spec

    t0 = time.perf_counter()
    announce_compile()
    spec = parse_spec({"name": "kernels", "mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 4},
                       "weights": {"Q": [1.0, 1.0, 1.0, 1.0], "R": [1.0, 1.0], "safety_radius": 0.5},
                       "robots": [{"start": [-0.1, 0.0, 1.0, 0.0], "goal": [1.0, 0.0]},
                                  {"start": [0.1, 0.0, -1.0, 0.0], "goal": [-1.0, 0.0]}]}, "kernels")
    graph = compile_spec(spec)
    # flooding first: it needs no chain kernel, which compile_chain_kernels may be compiling meanwhile
    for schedule, damping in (("flood", 0.5), ("sweep", 0.0), ("cluster", 0.0)):
        GBP(graph, schedule=schedule, damping=damping, max_iters=20).solve(raise_on_divergence=False)
    for shape in ((2, 2), (2, 2, 2)):
        linalg.add_at(np.zeros(shape), np.array([0, 0]), np.ones(shape))
    linalg.nonzero_rows(np.zeros((1, 2)), np.zeros((1, 2)))  # a hinge out of contact may not occur above
    return time.perf_counter() - t0


def compile_chain_kernels() -> None:
    """Compile the chain kernels (the exact pass and the substitution with its factor, a third of the
    compile) on tiny arrays of the types the engine passes: what a worker process does while
    :func:`compile_kernels` runs in the parent, which needs them last (``run_tasks(warm=)``)."""
    if not any(name in ("chain.chain_pass", "chain.factor_solve") for name in uncompiled()):
        return
    n, T1 = 2, 3
    ulam = np.broadcast_to(np.eye(n), (1, T1, n, n)).copy()
    rows = np.zeros((1, T1 - 1, n, 2 * n + 1))
    rows[0, :, :, :n], rows[0, :, :, n:2 * n] = -np.eye(n), np.eye(n)
    _, bel, cond, _ = chain.chain_pass(ulam, np.zeros((1, T1, n)), rows)
    chain.factor_solve(cond[0], bel[0, T1 - 1], np.ones((1, T1, n)))
