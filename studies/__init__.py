"""Study runners and the shipped specs (``studies/specs/*.toml``, found by name)."""

from __future__ import annotations

import os
from pathlib import Path

SPEC_DIR = Path(__file__).resolve().parent / "specs"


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
    from unigbp_bench.io import printable
    from unigbp_bench.spec import SpecError

    local = f"; to read the file {name!r} here, write ./{name}" if Path(name).exists() else \
        "; a spec file is given as a path (with a / or ending in .toml)"
    raise SpecError(printable(name), "", "no shipped spec of that name (`unigbp-bench specs` lists them: "
                    + ", ".join(shipped) + ")" + printable(local))
