"""Receding windows: where one engine's state goes in another whose window starts ``shift`` steps later.

A factor is keyed by its template and its variables' (robot, kind, step - shift); a variable by
(robot, kind, step). Factors and variables with the same key in both windows carry their messages,
means and linearisation point over.
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.solvers.gbp.reduced import ReducedGraph


def factor_keys(reduced: ReducedGraph, shift: int = 0) -> list:
    """Per message-passing batch: a key per factor, (template, ((robot, kind, step - shift), ...))."""
    g = reduced.graph
    rob, kind, step = reduced.vrobot, np.asarray(g.kind), reduced.vstep
    out = []
    for eb in reduced.batches:
        name = g.batches[eb.index].name
        out.append([(name, tuple(zip(rob[row].tolist(), kind[row].tolist(), (step[row] - shift).tolist(),
                                     strict=True))) for row in eb.ids])
    return out


def transfer_map(prev: ReducedGraph, new: ReducedGraph, shift: int):
    """Where ``prev``'s state goes in ``new`` when its window started ``shift`` steps earlier: message
    slots (dst, src) of the factors present in both, and variables (new, old)."""
    rows = {}
    for eb, keys in zip(prev.batches, factor_keys(prev, shift), strict=True):
        for f, key in enumerate(keys):
            rows[key] = eb.slots[f]
    dst, src = [], []
    for eb, keys in zip(new.batches, factor_keys(new, 0), strict=True):
        for f, key in enumerate(keys):
            old = rows.get(key)
            if old is not None:
                dst.append(eb.slots[f])
                src.append(old)
    dst = np.concatenate(dst) if dst else np.zeros(0, dtype=np.int64)
    src = np.concatenate(src) if src else np.zeros(0, dtype=np.int64)
    pg, g = prev.graph, new.graph
    kind = np.asarray(g.kind)
    old = np.array([pg.id(r, k, s + shift) if pg.has(r, k, s + shift) else -1 for r, k, s in
                    zip(new.vrobot.tolist(), kind.tolist(), new.vstep.tolist(), strict=True)], dtype=np.int64)
    moved = np.flatnonzero(old >= 0)
    return dst, src, moved, old[moved]
