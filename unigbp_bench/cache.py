"""The one cache of the project: content-keyed, verified entries that never serve a stale result.

A result is stored under a key that hashes what produced it: a name (``what``), its inputs (spec
fingerprints, settings, seeds), a hash of every ``.py`` file of the installed package (computed once
per process) and the versions of numpy, scipy, gtsam, control and filterpy. Any edit of the code, or
another version of a dependency, gives another key, so an old entry is never found again.

Each entry is one JSON file written atomically (:func:`unigbp_bench.io.atomic_write_bytes`)::

    {"format": "unigbp_bench-cache/1", "key": ..., "producer": ..., "sha256": ..., "value": ...}

``sha256`` is the checksum of the key, the producer and the value. On reading, a file that is
truncated, not JSON, of another format, under another key or whose checksum does not match (an edited
value) is reported on one line on stderr and recomputed, never reused.

Values keep their types through the round trip: ``None``, ``bool``, ``int``, ``float`` (``nan`` and
``inf`` included, bit-exact), ``str``, ``list``, ``tuple``, ``dict`` with any of these as keys, in
their order (``{5: ...}`` comes back with the integer key 5, not ``"5"``) and numpy arrays (dtype and
shape kept, bit-exact). numpy scalars come back as the Python scalars they equal.

>>> from unigbp_bench import cache
>>> v = cache.cached(folder, "demo", {"N": 5}, lambda: {5: np.arange(3.0)})   # doctest: +SKIP
"""

from __future__ import annotations

import base64
import functools
import hashlib
import importlib.util
import json
import math
import sys
from collections.abc import Callable
from pathlib import Path
from typing import Any

import numpy as np

from unigbp_bench.io import InputError, atomic_write_bytes, read_regular

FORMAT = "unigbp_bench-cache/1"

#: The packages whose source makes up :func:`source_hash` (pyproject's ``[tool.setuptools] packages``,
#: less the data-only ``studies.specs``).
PACKAGES = ("unigbp_bench", "unigbp_bench.solvers", "unigbp_bench.baselines", "unigbp_bench.studies")

#: The dependencies whose versions are part of every key (their numbers are what we compare against).
DEPENDENCIES = ("numpy", "scipy", "gtsam", "control", "filterpy")

#: The largest entry read (a study's runs with their arrays stay far below): a larger file is not an entry.
MAX_ENTRY_BYTES = 1 << 30

_ENTRY_KEYS = {"format", "key", "producer", "sha256", "value"}


class CorruptEntry(ValueError):
    """A cache file that cannot be trusted (the message says why)."""


# --------------------------------------------------------------------------------------------
# keys
# --------------------------------------------------------------------------------------------


def source_files() -> list[Path]:
    """Every ``.py`` file of the installed package (:data:`PACKAGES`), sorted, without duplicates."""
    files: set[Path] = set()
    for name in PACKAGES:
        found = importlib.util.find_spec(name)
        for folder in (found.submodule_search_locations or []) if found is not None else []:
            files.update(p.resolve() for p in Path(folder).rglob("*.py") if "__pycache__" not in p.parts)
    return sorted(files)


def hash_files(files) -> str:
    """sha256 (hex) of the files' names (with their folder's name) and bytes, in the order given."""
    h = hashlib.sha256()
    for path in files:
        path = Path(path)
        h.update(f"{path.parent.name}/{path.name}\0".encode())
        h.update(path.read_bytes())
        h.update(b"\0")
    return h.hexdigest()


@functools.cache
def source_hash() -> str:
    """:func:`hash_files` of :func:`source_files`: the package's own source.

    Computed once per process; an edit of any ``.py`` file of the package changes it.
    """
    return hash_files(source_files())


@functools.cache
def dependency_versions() -> dict[str, str | None]:
    """Installed version of each of :data:`DEPENDENCIES` (None when not installed)."""
    from importlib.metadata import PackageNotFoundError, version

    out: dict[str, str | None] = {}
    for name in DEPENDENCIES:
        try:
            out[name] = version(name)
        except PackageNotFoundError:
            out[name] = None
    return out


def _canonical(obj) -> bytes:
    return json.dumps(obj, sort_keys=True, separators=(",", ":"), allow_nan=False).encode()


def cache_key(what: str, inputs: dict) -> str:
    """The key of a result: a hash of ``what``, its ``inputs``, :func:`source_hash` and the versions.

    Parameters
    ----------
    what : str
        What is computed (``"study-run"``, ``"verify-claims"``, ...).
    inputs : dict
        Everything else it depends on, as values :func:`encode` accepts (spec fingerprints, settings,
        seeds).

    Returns
    -------
    str
        32 hex digits.
    """
    doc = {"what": what, "inputs": encode(inputs), "source": source_hash(), "versions": dependency_versions()}
    return hashlib.sha256(_canonical(doc)).hexdigest()[:32]


# --------------------------------------------------------------------------------------------
# values <-> JSON, types kept
# --------------------------------------------------------------------------------------------


def encode(value) -> Any:
    """``value`` as plain JSON data that :func:`decode` turns back into an equal value of the same types.

    Raises
    ------
    TypeError
        For a type the cache does not store (objects, object arrays, dataclasses: store their fields).
    """
    if value is None or isinstance(value, bool | str):
        return value
    if isinstance(value, np.bool_):
        return bool(value)
    if isinstance(value, int | np.integer):
        return int(value)
    if isinstance(value, float | np.floating):
        v = float(value)
        return v if math.isfinite(v) else {"__float__": repr(v)}
    if isinstance(value, list):
        return [encode(v) for v in value]
    if isinstance(value, tuple):
        return {"__tuple__": [encode(v) for v in value]}
    if isinstance(value, dict):
        if all(isinstance(k, str) and not k.startswith("__") for k in value):
            return {k: encode(v) for k, v in value.items()}
        return {"__dict__": [[encode(k), encode(v)] for k, v in value.items()]}
    if isinstance(value, np.ndarray):
        if value.dtype.hasobject:
            raise TypeError("the cache does not store object arrays")
        data = base64.b64encode(np.ascontiguousarray(value).tobytes()).decode("ascii")
        return {"__ndarray__": data, "dtype": value.dtype.str, "shape": list(value.shape)}
    raise TypeError(f"the cache does not store {type(value).__name__} values")


def decode(obj) -> Any:
    """The inverse of :func:`encode`."""
    if isinstance(obj, list):
        return [decode(v) for v in obj]
    if not isinstance(obj, dict):
        return obj
    if "__float__" in obj:
        return float(obj["__float__"])
    if "__tuple__" in obj:
        return tuple(decode(v) for v in obj["__tuple__"])
    if "__dict__" in obj:
        return {_hashable(decode(k)): decode(v) for k, v in obj["__dict__"]}
    if "__ndarray__" in obj:
        a = np.frombuffer(base64.b64decode(obj["__ndarray__"], validate=True), dtype=np.dtype(obj["dtype"]))
        return a.reshape(obj["shape"]).copy()
    return {k: decode(v) for k, v in obj.items()}


def _hashable(k):
    return tuple(_hashable(v) for v in k) if isinstance(k, list) else k


# --------------------------------------------------------------------------------------------
# entries
# --------------------------------------------------------------------------------------------


def _checksum(key: str, producer, value) -> str:
    return hashlib.sha256(_canonical({"key": key, "producer": producer, "value": value})).hexdigest()


def write_entry(path, key: str, value, producer) -> Path:
    """Store ``value`` at ``path`` (atomically) under ``key``, with its checksum and ``producer``
    (what made it: a name and the inputs, for a reader of the file; JSON data)."""
    enc, prod = encode(value), encode(producer)
    doc = {"format": FORMAT, "key": key, "producer": prod, "sha256": _checksum(key, prod, enc), "value": enc}
    # the checksum is over the canonical (sorted) form; the file keeps the value's order of keys
    return atomic_write_bytes(path, json.dumps(doc, separators=(",", ":"), allow_nan=False).encode())


def read_entry(path, key: str):
    """The value stored at ``path`` under ``key``.

    Raises
    ------
    FileNotFoundError
        No entry.
    CorruptEntry
        The file is not a regular file (a FIFO, a folder: never opened for a blocking read), larger than
        :data:`MAX_ENTRY_BYTES`, truncated, not JSON, of another format, under another key, or was edited
        (checksum).
    """
    try:
        raw = read_regular(path, MAX_ENTRY_BYTES)
    except InputError as e:
        raise CorruptEntry(str(e)) from None
    try:
        doc = json.loads(raw.decode("utf-8"))
    except (UnicodeDecodeError, json.JSONDecodeError) as e:
        raise CorruptEntry(f"unreadable ({len(raw)} bytes, truncated or not JSON: {e})") from None
    if not isinstance(doc, dict) or set(doc) != _ENTRY_KEYS or doc["format"] != FORMAT:
        raise CorruptEntry(f"not a {FORMAT} entry")
    if doc["key"] != key:
        raise CorruptEntry("stored under another key")
    if doc["sha256"] != _checksum(doc["key"], doc["producer"], doc["value"]):
        raise CorruptEntry("checksum mismatch (the file was changed after it was written)")
    try:
        return decode(doc["value"])
    except (KeyError, TypeError, ValueError) as e:
        raise CorruptEntry(f"cannot decode the value: {e}") from None


MISSING = object()  #: what :func:`load` returns when there is no usable entry


def load(path, key: str):
    """The value at ``path`` under ``key``, or :data:`MISSING` when there is none or it cannot be
    trusted (reported on one line on stderr; the caller recomputes and overwrites it)."""
    try:
        return read_entry(path, key)
    except FileNotFoundError:
        return MISSING
    except OSError as e:
        report(path, f"cannot read: {e.strerror}")
    except CorruptEntry as e:
        report(path, str(e))
    return MISSING


def report(path, reason: str) -> None:
    """The one line on stderr for an entry that is not reused."""
    print(f"cache: {path}: {reason}; recomputing", file=sys.stderr)


def entry_path(folder, name: str, key: str) -> Path:
    """Where the entry ``name`` with ``key`` lives: ``folder/<name>-<key>.json``."""
    return Path(folder) / f"{name}-{key}.json"


def cached(folder, name: str, inputs: dict, compute: Callable[[], Any]):
    """``compute()``, or its stored value when the same ``name``, ``inputs``, source and dependency
    versions produced it before (``folder/<name>-<key>.json``). A corrupt entry is reported and recomputed.
    """
    key = cache_key(name, inputs)
    path = entry_path(folder, name, key)
    value = load(path, key)
    if value is MISSING:
        value = compute()
        write_entry(path, key, value, {"what": name, "inputs": inputs})
    return value
