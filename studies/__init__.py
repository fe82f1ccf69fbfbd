"""Study runners and the shipped specs (``studies/specs/*.toml``, found by name)."""

from __future__ import annotations

from pathlib import Path

SPEC_DIR = Path(__file__).resolve().parent / "specs"


def shipped_specs() -> dict[str, Path]:
    """Name -> path of every shipped spec (``exp1``, ``exp2``, ...)."""
    return {p.stem: p for p in sorted(SPEC_DIR.glob("*.toml"))}


def find_spec(name_or_path) -> Path:
    """A path as given when it exists, else the shipped spec of that name (``exp1`` or ``exp1.toml``)."""
    p = Path(name_or_path)
    if p.exists():
        return p
    shipped = shipped_specs()
    stem = p.name[:-5] if p.name.endswith(".toml") else p.name
    if str(p.parent) == "." and stem in shipped:
        return shipped[stem]
    return p
