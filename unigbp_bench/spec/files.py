"""Spec files: reading one safely, finding a shipped one by name, and loading either into a :class:`Spec`.

The shipped specs are data files of ``unigbp_bench.studies.specs``; their folder is located without
importing :mod:`unigbp_bench.studies` (the core never imports the studies).
"""

from __future__ import annotations

import importlib.util
import os
import tomllib
from pathlib import Path

from unigbp_bench.io import InputError, printable, read_regular
from unigbp_bench.spec.checker import MAX_INTEGER
from unigbp_bench.spec.errors import SpecError
from unigbp_bench.spec.model import Spec
from unigbp_bench.spec.overrides import OVERRIDE_SOURCE, apply_overrides, key_text, parse_override
from unigbp_bench.spec.schema import MAX_NESTING, parse_spec

MAX_SPEC_BYTES = 1 << 20  # a spec file is read only up to 1 MiB (the shipped ones are < 2 KiB)


def _shipped_dir() -> Path:
    """The folder of the shipped specs, ``<unigbp_bench.studies>/specs``, found without importing the studies."""
    found = importlib.util.find_spec("unigbp_bench.studies")
    if found is None or not found.submodule_search_locations:
        # imported from a source checkout's root (the working folder first on sys.path): the source layout
        return Path(__file__).resolve().parents[2] / "studies" / "specs"
    return Path(next(iter(found.submodule_search_locations))).resolve() / "specs"


#: The folder of the shipped specs (``studies/specs/*.toml``).
SPEC_DIR = _shipped_dir()


def shipped_specs() -> dict[str, Path]:
    """Name -> path of every shipped spec (``exp1``, ``exp2``, ...)."""
    return {p.stem: p for p in sorted(SPEC_DIR.glob("*.toml"))}


def looks_like_path(text: str) -> bool:
    """True when ``text`` names a file: it contains a path separator or ends in ``.toml``."""
    text = str(text)
    return os.sep in text or (os.altsep is not None and os.altsep in text) or text.endswith(".toml")


def find_spec(name_or_path) -> Path:
    """The file a spec argument means, by one rule that a file in the working folder cannot bend.

    * A :class:`~pathlib.Path`, or a string that looks like a path (``./exp1``, ``dir/x``,
      ``my.toml``): that file. ``exp1.toml`` with no such file in the working folder is the shipped
      ``exp1``.
    * Any other string is a shipped spec's name: ``exp1`` is always the shipped exp1, whatever
      files or folders called ``exp1`` the working folder holds (a study's output folder
      included). To read a local file of that name, write ``./exp1``.

    Raises
    ------
    SpecError
        A bare name that is not a shipped spec (one line; it says how to name a file instead).
    """
    shipped = shipped_specs()
    if isinstance(name_or_path, Path) or looks_like_path(name_or_path):
        p = Path(name_or_path)
        if not p.exists() and str(p.parent) == "." and p.name.endswith(".toml") and p.name[:-5] in shipped:
            return shipped[p.name[:-5]]
        return p
    name = str(name_or_path)
    if name in shipped:
        return shipped[name]

    local = f"; to read the file {name!r} here, write ./{name}" if Path(name).exists() else \
        "; a spec file is given as a path (with a / or ending in .toml)"
    raise SpecError(printable(name), "", "no shipped spec of that name (`unigbp-bench specs` lists them: "
                    + ", ".join(shipped) + ")" + printable(local))


def read_spec_file(path: Path, shown: str | None = None) -> str:
    """The text of a spec file, read without blocking and never more than :data:`MAX_SPEC_BYTES`.

    Only a regular file is read: a folder, a device (``/dev/zero``), a FIFO or a socket is refused
    before it is opened for reading, and the open is non-blocking, so a FIFO that appears in between
    cannot hang the reader either.

    Parameters
    ----------
    path : Path
        The file.
    shown : str, optional
        The name error messages use (default: ``path.name``).

    Raises
    ------
    SpecError
        Missing, not a regular file, larger than the cap, unreadable or not UTF-8 (one line).
    """
    shown = path.name if shown is None else shown
    try:
        data = read_regular(path, MAX_SPEC_BYTES)
    except FileNotFoundError:
        raise SpecError(shown, "", "no such file (and no shipped spec of that name; "
                        "`unigbp-bench specs` lists them)") from None
    except InputError as e:
        if e.kind == "folder":
            raise SpecError(shown, "", "is a folder, not a spec file") from None
        if e.kind == "large":
            raise SpecError(shown, "", f"larger than {MAX_SPEC_BYTES // 1024} KiB, the most a spec file may be") \
                from None
        raise SpecError(shown, "", f"{e}; a spec is read only from a regular file") \
            from None
    except OSError as e:
        raise SpecError(shown, "", f"cannot read: {e.strerror}") from None
    try:
        # utf-8-sig: a byte-order mark some editors write at the start is not part of the TOML
        return data.decode("utf-8-sig")
    except UnicodeDecodeError as e:
        raise SpecError(shown, "", f"not UTF-8 text (byte {e.start})") from None


def load_spec(path: str | Path, overrides=()) -> Spec:
    """Read and validate a spec file; a bare name (``exp1``) finds a shipped spec.

    The keys, their defaults and their meaning are listed in docs/model.md, section 8;
    ``unigbp-bench init FILE`` writes a commented starter.

    Parameters
    ----------
    path : str or Path
        A TOML file, or the name of a shipped spec (``"exp1"``, ``"exp2"``, ``"exp3"``; see
        ``unigbp-bench specs``). A string is a file path when it looks like one (it contains a path
        separator or ends in ``.toml``), otherwise a shipped spec's name
        (:func:`find_spec`); a :class:`~pathlib.Path` is always a file path.
    overrides : sequence of str
        ``KEY=VALUE`` texts applied to the document before validation (see
        :func:`apply_overrides`), as ``--set`` does.

    Returns
    -------
    Spec
        Validated and immutable: weights as (n, n) / (m, m) precision matrices, sigmas as standard
        deviations, continuous-time ``A`` (n, n) and ``B`` (n, m), ``dt`` (s), ``horizon`` N (steps).

    Raises
    ------
    SpecError
        When the file is missing, not a regular file, too large, nested too deep, is not TOML, or
        breaks a rule (one-line message naming the file and the key, e.g.
        ``error: exp1.toml: weights.Q: expected 4 values, got 3``; every error of the spec on that
        line, up to :data:`MAX_ERRORS`, see :func:`further_errors`; an error a ``--set`` caused names
        that ``--set``).

    Examples
    --------
    >>> import unigbp_bench as ub
    >>> spec = ub.load_spec("exp1")
    >>> spec.mode, spec.n_robots, spec.horizon, spec.dt
    ('tracking', 2, 200, 0.1)
    """
    p = find_spec(path)
    shown = printable(p.name or str(p.resolve()))  # `./` has no name: its folder's path
    text = read_spec_file(p, shown)
    try:
        doc = tomllib.loads(text)
    except tomllib.TOMLDecodeError as e:
        raise SpecError(shown, "", f"not valid TOML: {e}") from None
    except RecursionError:
        raise SpecError(shown, "", f"tables and arrays nested too deep (at most {MAX_NESTING})") from None
    except ValueError:  # an integer of more digits than Python converts (sys.get_int_max_str_digits)
        raise SpecError(shown, "", f"an integer with too many digits (TOML integers are 64-bit, at most "
                        f"{MAX_INTEGER})") from None
    check_integers(doc, shown)
    return spec_from_doc(doc, shown, overrides)


def spec_from_doc(doc: dict, shown: str, overrides=()) -> Spec:
    """Validate a spec document (TOML's, read from ``shown``, or generated: ``init --scenario``'s) with
    the ``KEY=VALUE`` texts of ``overrides`` (``--set``) applied.

    Raises
    ------
    SpecError
        As :func:`load_spec`: every error on one line, an error an override caused named after it.
    """
    overrides = tuple(overrides or ())
    changed = apply_overrides(doc, overrides) if overrides else doc
    if overrides:
        check_integers(changed, OVERRIDE_SOURCE)
    try:
        return parse_spec(changed, source=shown)
    except SpecError as first:
        errors = [first, *further_errors(changed, first, shown)]
    if overrides:
        errors = [_blame(e, doc, overrides, shown) for e in errors]
    return _raise_all(errors)


#: The most errors one message names (each found by parsing the spec again without the key at fault).
MAX_ERRORS = 10


def further_errors(doc: dict, first: SpecError, source: str) -> list[SpecError]:
    """The spec errors after ``first``: the key at fault is removed (an unknown key with a close match is
    read as that match, ``horizn`` as ``horizon``, when the table lacks it) and the document parsed again,
    up to :data:`MAX_ERRORS` in all. An error of a removed key (``missing key``), or of the document as a
    whole, ends the search: it would be a consequence of the removal, not the user's."""
    import copy
    import re

    work, removed, out, err = copy.deepcopy(doc), [], [], first
    while len(out) < MAX_ERRORS - 1:
        hint = re.search(r"unknown key \(did you mean '([A-Za-z0-9_]+)'\?\)", err.message)
        table_key = _remove(work, err.key, hint.group(1) if hint else None)
        if table_key is None:
            break
        removed.append(table_key)
        try:
            parse_spec(work, source=source)
            break
        except SpecError as e:
            if not e.key or any(key_covers(r, e.key) or key_covers(e.key, r) for r in removed):
                break
            out.append(e)
            err = e
    return out


def _remove(doc: dict, key: str, rename: str | None = None) -> str | None:
    """Delete the table entry a dotted key names (an element ``[i]`` or a sub-key deletes the entry that holds
    it), or move it to ``rename`` in its table when that name is free; returns the entry's key, or None
    when ``key`` names no table entry."""
    try:
        path, _ = parse_override(f"{key}=0") if key else (None, None)
    except SpecError:
        return None
    if not path:
        return None
    node, last = doc, None
    for i, step in enumerate(path):
        if isinstance(step, int):
            if not isinstance(node, list) or not 0 <= step < len(node):
                break
        elif not isinstance(node, dict) or step not in node:
            break
        else:
            last = (node, step, i)
        node = node[step]
    if last is None:
        return None
    table, name, i = last
    value = table.pop(name)
    if rename is not None and rename not in table:
        table[rename] = value
    return key_text(path[: i + 1])


def _raise_all(errors: list[SpecError]):
    """Raise the first error, the others after it on the same line (their source only where it differs)."""
    first = errors[0]
    rest = [(f"{e.source}: " if e.source != first.source else "") + (f"{e.key}: " if e.key else "") + e.message
            for e in errors[1:]]
    if not rest:
        raise first
    raise SpecError(first.source, first.key, "; ".join([first.message, *rest]))


def _blame(err: SpecError, doc: dict, overrides: tuple[str, ...], shown: str) -> SpecError:
    """The error of a spec with ``--set`` overrides, named after what caused it.

    A key an override set (or a key inside it) is the override's fault: ``--set KEY=VALUE: KEY: ...``.
    Otherwise, if the file alone is valid, the overrides broke a rule between keys (``file (with --set
    ...)``); if not, the file's own error stands.
    """
    keys = [parse_override(t)[0] for t in overrides]
    for text, path in zip(reversed(overrides), reversed(keys), strict=True):
        if key_covers(key_text(path), err.key):
            return SpecError(f"{OVERRIDE_SOURCE} {text}", err.key, err.message)
    try:
        parse_spec(doc, source=shown)
    except SpecError:
        return err
    return SpecError(f"{shown} (with {' '.join(OVERRIDE_SOURCE + ' ' + t for t in overrides)})", err.key,
                     err.message)


def key_covers(outer: str, key: str) -> bool:
    """Whether dotted key ``key`` is ``outer`` or inside it (``time`` covers ``time.horizon``)."""
    return key == outer or (key.startswith(outer) and key[len(outer)] in ".[")


def check_integers(doc, source: str, where: str = "") -> None:
    """Refuse an integer beyond 64 bits anywhere in a TOML document (TOML integers are 64-bit).

    Raises
    ------
    SpecError
        Naming the dotted key of the first such integer.
    """
    stack = [(where, doc)]
    while stack:  # iterative: a document nested as deep as the TOML reader allows is walked too
        where, node = stack.pop()
        items = node.items() if isinstance(node, dict) else enumerate(node) if isinstance(node, list) else ()
        for k, v in items:
            key = f"{where}[{k}]" if isinstance(k, int) else (f"{where}.{k}" if where else str(k))
            if isinstance(v, int) and not isinstance(v, bool) and abs(v) > MAX_INTEGER:
                raise SpecError(source, key, f"an integer of {len(str(abs(v)))} digits, beyond the 64 bits of a "
                                f"TOML integer (at most {MAX_INTEGER})")
            if isinstance(v, dict | list):
                stack.append((key, v))
