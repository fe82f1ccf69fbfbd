"""The engine's compiled kernels (numba, :mod:`.chain` and :mod:`.linalg`): which have no on-disk cache yet,
and a one-line notice before the first use compiles them.

numba compiles a kernel on its first call with given argument types and caches the machine code beside
the module (``__pycache__``); a fresh installation compiles every kernel it uses once, which takes seconds,
and every later process loads them. The notice tells a person
at a terminal why the first command waits; it says nothing when stderr is not a terminal (logs, CI).
"""

from __future__ import annotations

import os
import sys

from numba.core.registry import CPUDispatcher

from unigbp_bench.solvers import chain, linalg

_announced = False


def uncompiled() -> list[str]:
    """Names of the compiled kernels with no on-disk cache index yet (numba compiles them on first use)."""
    out = []
    for module in (chain, linalg):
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
          "about 20 s; later runs load them", file=stream, flush=True)
    return True
