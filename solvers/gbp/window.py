"""Receding windows: where one engine's state goes in another whose window starts ``shift`` steps later.

A variable is keyed by (robot, kind, step); in the earlier window by (robot, kind, step - shift). A
factor is keyed by its template and its variables' keys, slot by slot. Factors and variables with the
same key in both windows carry their messages, means and linearisation point over. The keys are
integer codes and the matching is a sort (:func:`transfer_map`): no Python loop over factors or
variables, which matters where a team's window is compiled anew at every control step as its
neighbours change (64 robots: about 20 000 factors).
"""

from __future__ import annotations

import numpy as np

from unigbp_bench.solvers.gbp.reduced import ReducedGraph


def variable_codes(reduced: ReducedGraph, shift: int, kinds: dict, span: int) -> np.ndarray:
    """(V,) one integer per variable for (robot, kind, step - shift): ``kinds`` numbers the kinds,
    ``span`` bounds step - shift + ``span // 2`` (shared by the two windows compared)."""
    kind = np.array([kinds[k] for k in reduced.graph.kind], dtype=np.int64)
    return (reduced.vrobot * len(kinds) + kind) * span + (reduced.vstep - shift + span // 2)


def factor_keys(reduced: ReducedGraph, codes: np.ndarray, only: dict | None = None) -> dict:
    """Per template name: (keys (F, k) of its factors, the variable codes slot by slot; slots (F, k),
    their message rows), over every message-passing batch of that template (of a batch in ``only``,
    {batch index: factor rows}, those factors alone)."""
    g = reduced.graph
    out = {}
    for eb in reduced.batches:
        key = (g.batches[eb.index].name, eb.ids.shape[1])
        rows = None if only is None else only.get(eb.index)
        ids, slots = (eb.ids, eb.slots) if rows is None else (eb.ids[rows], eb.slots[rows])
        out.setdefault(key, []).append((codes[ids], slots))
    return {key: (np.concatenate([k for k, _ in parts]), np.concatenate([s for _, s in parts]))
            for key, parts in out.items()}


def match_rows(old: np.ndarray, new: np.ndarray) -> np.ndarray:
    """For each row of ``new`` (n, k) the row of ``old`` (m, k) equal to it, or -1 (rows are unique;
    entries are non-negative integers)."""
    rows = np.concatenate([old, new])
    base = int(rows.max()) + 1 if rows.size else 1
    if base ** rows.shape[1] < 2 ** 62:  # one integer per row: a plain sort, far faster than unique rows
        keys = rows @ (base ** np.arange(rows.shape[1], dtype=np.int64))
        order = np.argsort(keys[:len(old)], kind="stable")
        sorted_old = keys[:len(old)][order]
        pos = np.clip(np.searchsorted(sorted_old, keys[len(old):]), 0, max(len(old) - 1, 0))
        found = (sorted_old[pos] == keys[len(old):]) if len(old) else np.zeros(len(new), dtype=bool)
        return np.where(found, order[pos] if len(old) else -1, -1)
    _, inverse = np.unique(rows, axis=0, return_inverse=True)
    inverse = inverse.reshape(-1)
    at = np.full(int(inverse.max()) + 1, -1, dtype=np.int64)
    at[inverse[:len(old)]] = np.arange(len(old))
    return at[inverse[len(old):]]


def transfer_map(prev: ReducedGraph, new: ReducedGraph, shift: int, carried: dict | None = None):
    """Where ``prev``'s state goes in ``new`` when its window started ``shift`` steps earlier: message
    slots (dst, src) of the factors present in both, and variables (new, old). ``carried``, {batch index
    of ``prev``: factor rows}, names the only factors of those batches whose messages are wanted (a team's
    hinges that hold one: the others' are zero, as a new window's are)."""
    kinds = {k: i for i, k in enumerate(sorted(set(prev.graph.kind) | set(new.graph.kind)))}
    steps = np.concatenate([prev.vstep - shift, new.vstep])
    span = 2 * (int(np.abs(steps).max()) + 1) if steps.size else 2
    old_codes, new_codes = variable_codes(prev, shift, kinds, span), variable_codes(new, 0, kinds, span)
    dst, src = [np.zeros(0, dtype=np.int64)], [np.zeros(0, dtype=np.int64)]
    old_factors = factor_keys(prev, old_codes, carried)
    for key, (codes, slots) in factor_keys(new, new_codes).items():
        if key not in old_factors:
            continue
        old_keys, old_slots = old_factors[key]
        at = match_rows(old_keys, codes)
        hit = at >= 0
        dst.append(slots[hit].reshape(-1))
        src.append(old_slots[at[hit]].reshape(-1))
    old = match_rows(old_codes[:, None], new_codes[:, None])
    moved = np.flatnonzero(old >= 0)
    return np.concatenate(dst), np.concatenate(src), moved, old[moved]
