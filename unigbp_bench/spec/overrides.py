"""``--set KEY=VALUE``: overrides of the raw TOML document, validated afterwards by the same schema."""

from __future__ import annotations

import copy
import re
import tomllib

from unigbp_bench.spec.checker import kind_of
from unigbp_bench.spec.errors import SpecError
from unigbp_bench.spec.schema import MAX_NESTING

OVERRIDE_SOURCE = "--set"
MAX_OVERRIDE_CHARS = 100_000  # one --set text; a spec file is at most 1 MiB


def scan(text: str):
    """Each character of a TOML value text with the brackets open around it: yields ``(ch, depth, quoted)``,
    ``depth`` the ``[``/``{`` open after ``ch`` (outside quoted strings), ``quoted`` whether ``ch`` is in
    a string or is one of its quotes."""
    depth, quote = 0, None
    for ch in text:
        if quote:
            quote = None if ch == quote else quote
            yield ch, depth, True
            continue
        if ch in "\"'":
            quote = ch
            yield ch, depth, True
            continue
        depth += (ch in "[{") - (ch in "]}")
        yield ch, depth, False


def nesting(text: str) -> int:
    """The deepest count of ``[``/``{`` open at once in ``text``, outside quoted strings."""
    return max((d for _, d, _ in scan(text)), default=0)


def parse_override(text: str) -> tuple[list[str | int], object]:
    """``"weights.sigma_dynamics=1e-4"`` -> (``["weights", "sigma_dynamics"]``, ``1e-4``).

    The key is dotted, with ``[i]`` for an element of an array of tables (``robots[0].start``). The
    value is a TOML value (``1e-4``, ``100``, ``true``, ``[0, 0, 0, 0]``, ``"flood"``); a bare word
    that is not TOML (``flood``) is taken as a string.

    Raises
    ------
    SpecError
        One line naming the override, when it is not ``KEY=VALUE`` or the key is malformed.
    """
    if any(ch in text for ch in "\n\r\x0b\x0c\x1c\x1d\x1e\x85\u2028\u2029"):
        # one override sets one key: a line break would smuggle in further TOML statements
        raise SpecError(OVERRIDE_SOURCE, "", f"one KEY=VALUE per --set, on one line; got a line break in {text!r}")
    key, sep, raw = text.partition("=")
    key, raw = key.strip(), raw.strip()
    if len(text) > MAX_OVERRIDE_CHARS:
        raise SpecError(OVERRIDE_SOURCE, key[:40], f"longer than {MAX_OVERRIDE_CHARS} characters")
    if not sep or not key or not raw:
        raise SpecError(OVERRIDE_SOURCE, key or text, f"expected KEY=VALUE, got {text!r}")
    path: list[str | int] = []
    for part in key.split("."):
        m = re.fullmatch(r"([A-Za-z_][A-Za-z0-9_]*)((?:\[\d+\])*)", part)
        if m is None:
            raise SpecError(OVERRIDE_SOURCE, key, "not a dotted spec key (e.g. weights.sigma_dynamics, "
                            "robots[0].start)")
        path.append(m.group(1))
        path += [int(i) for i in re.findall(r"\[(\d+)\]", m.group(2))]
    if nesting(raw) > MAX_NESTING:
        raise SpecError(OVERRIDE_SOURCE, key, f"arrays and tables nested too deep (at most {MAX_NESTING})")
    try:
        value = tomllib.loads(f"v = {raw}")["v"]
    except RecursionError:
        raise SpecError(OVERRIDE_SOURCE, key, f"arrays and tables nested too deep (at most {MAX_NESTING})") from None
    except ValueError as e:  # an integer of more digits than Python converts (TOMLDecodeError is a ValueError)
        if not isinstance(e, tomllib.TOMLDecodeError):
            raise SpecError(OVERRIDE_SOURCE, key, "a number with too many digits") from None
        if not re.fullmatch(r"[A-Za-z_][A-Za-z0-9_\-]*", raw):
            raise SpecError(OVERRIDE_SOURCE, key, f"not a TOML value: {raw!r}") from None
        value = raw
    return path, value


def key_text(path) -> str:
    """``["robots", 0, "start"]`` -> ``"robots[0].start"``."""
    return "".join(f"[{p}]" if isinstance(p, int) else ("." if i else "") + p for i, p in enumerate(path))


def apply_overrides(doc: dict, overrides=()) -> dict:
    """A copy of the TOML document ``doc`` with each ``KEY=VALUE`` of ``overrides`` set.

    Missing tables on the way are created (``solver.damping=0.5`` on a spec without ``[solver]``);
    whether the key exists and the value is valid is then :func:`parse_spec`'s to say, so a bad key
    or value is refused with the loader's own one-line message.

    Raises
    ------
    SpecError
        When an override is malformed or walks through something that is not a table or array.
    """
    doc = copy.deepcopy(doc)
    for text in overrides or ():
        path, value = parse_override(text)
        node = doc
        for i, step in enumerate(path):
            last = i == len(path) - 1
            where = key_text(path[: i + 1])
            if isinstance(step, int):
                if not isinstance(node, list) or not -len(node) <= step < len(node):
                    parent = key_text(path[:i])
                    if not isinstance(node, list):
                        raise SpecError(OVERRIDE_SOURCE, where, f"{parent} is not an array of tables "
                                        f"(it is {kind_of(node)}); an index [i] needs one, e.g. robots[0].start")
                    has = f"has {len(node)} (indices 0 to {len(node) - 1})" if node else "is empty"
                    raise SpecError(OVERRIDE_SOURCE, where, f"no such element: {parent} {has}")
                if last:
                    node[step] = value
                else:
                    node = node[step]
                continue
            if not isinstance(node, dict):
                raise SpecError(OVERRIDE_SOURCE, where, f"{key_text(path[:i])} is not a table")
            if last:
                node[step] = value
            else:
                node = node.setdefault(step, [] if isinstance(path[i + 1], int) else {})
    return doc
