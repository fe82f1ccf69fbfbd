"""Reading values out of a parsed TOML table: each read checks its type, shape and range, and fails
with a :class:`~unigbp_bench.spec.errors.SpecError` naming the dotted key."""

from __future__ import annotations

import math

import numpy as np

from unigbp_bench.spec.errors import SpecError

#: The largest integer a spec key takes (int64's): beyond it, no count or seed means anything.
MAX_INTEGER = 2 ** 63 - 1


class Checker:
    """Reads values out of a TOML table, raising :class:`SpecError` with the dotted key."""

    def __init__(self, source: str):
        self.source = source

    def fail(self, key: str, message: str):
        raise SpecError(self.source, key, message)

    def table(self, doc: dict, key: str, allowed: set[str], required: bool = False) -> dict:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if required:
                self.fail(key, "missing section")
            return {}
        value = doc[name]
        if not isinstance(value, dict):
            self.fail(key, f"expected a table, got {kind_of(value)}")
        self.no_unknown(value, key, allowed)
        return value

    def no_unknown(self, doc: dict, prefix: str, allowed: set[str]) -> None:
        for k in doc:
            if k not in allowed:
                hint = closest(k, allowed)
                dotted = f"{prefix}.{k}" if prefix else k
                self.fail(dotted, "unknown key" + (f" (did you mean '{hint}'?)" if hint else ""))

    def number(self, doc: dict, key: str, default=None, positive=False, nonneg=False) -> float:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return float(default)
        v = doc[name]
        if isinstance(v, bool) or not isinstance(v, int | float):
            self.fail(key, f"expected a number, got {kind_of(v)}")
        v = self.finite(key, v)
        if not math.isfinite(v):
            self.fail(key, f"expected a finite number, got {v}")
        if positive and v <= 0:
            self.fail(key, f"must be > 0, got {v:g}")
        if nonneg and v < 0:
            self.fail(key, f"must be >= 0, got {v:g}")
        return v

    def integer(self, doc: dict, key: str, default=None, minimum=None) -> int:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return int(default)
        v = doc[name]
        if isinstance(v, bool) or not isinstance(v, int):
            self.fail(key, f"expected an integer, got {kind_of(v)}")
        if abs(v) > MAX_INTEGER:
            self.fail(key, f"must be at most {MAX_INTEGER} in magnitude, got {kind_of(v)}")
        if minimum is not None and v < minimum:
            self.fail(key, f"must be >= {minimum}, got {v}")
        return v

    def choice(self, doc: dict, key: str, options: tuple[str, ...], default=None) -> str:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key (one of " + ", ".join(repr(o) for o in options) + ")")
            return default
        v = doc[name]
        if not isinstance(v, str) or v not in options:
            self.fail(key, f"expected one of {', '.join(repr(o) for o in options)}, got {v!r}")
        return v

    def vector(self, doc: dict, key: str, size: int, default=None, positive=False, nonneg=False,
               scalar_ok=False) -> np.ndarray:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            if default is None:
                self.fail(key, "missing key")
            return np.broadcast_to(np.asarray(default, dtype=np.float64), (size,)).copy()
        v = doc[name]
        if scalar_ok and isinstance(v, int | float) and not isinstance(v, bool):
            v = [v] * size
        out = self.numbers(v, key, size)
        if positive and np.any(out <= 0):
            self.fail(key, f"all values must be > 0, got {fmt_values(out)}")
        if nonneg and np.any(out < 0):
            self.fail(key, f"all values must be >= 0, got {fmt_values(out)}")
        return out

    def boolean(self, doc: dict, key: str, default: bool) -> bool:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            return default
        v = doc[name]
        if not isinstance(v, bool):
            self.fail(key, f"expected true or false, got {kind_of(v)}")
        return v

    def finite(self, key: str, v: int | float) -> float:
        """``v`` as a finite float64; an integer beyond float64's range or a NaN/inf is refused."""
        try:
            x = float(v)
        except OverflowError:
            self.fail(key, f"expected a finite number, got {kind_of(v)}, beyond float64's range (about 1.8e308)")
        if not math.isfinite(x):
            self.fail(key, f"expected a finite number, got {x}")
        return x

    def in_range(self, key: str, v, bounds) -> None:
        """Refuse ``v`` outside ``bounds`` (a :class:`unigbp_bench.settings.Range`), with its rule."""
        rule = bounds.broken(v)
        if rule is not None:
            self.fail(key, f"{rule}, got {v if isinstance(v, int) else format(v, 'g')}")

    def numbers(self, v, key: str, size: int) -> np.ndarray:
        """A raw TOML value that must be a list of ``size`` finite numbers."""
        if not isinstance(v, list):
            self.fail(key, f"expected a list of {size} numbers, got {kind_of(v)}")
        if len(v) != size:
            self.fail(key, f"expected {size} values, got {len(v)}")
        out = np.empty(size)
        for i, x in enumerate(v):
            if isinstance(x, bool) or not isinstance(x, int | float):
                self.fail(f"{key}[{i}]", f"expected a number, got {kind_of(x)}")
            x = self.finite(f"{key}[{i}]", x)
            out[i] = x
        return out

    def matrix(self, doc: dict, key: str, rows: int | None, cols: int | None) -> np.ndarray:
        name = key.rsplit(".", 1)[-1]
        if name not in doc:
            self.fail(key, "missing key")
        v = doc[name]
        if not isinstance(v, list) or not v or not all(isinstance(r, list) for r in v):
            self.fail(key, f"expected a nested list (matrix), got {kind_of(v)}")
        if rows is not None and len(v) != rows:
            self.fail(key, f"expected {rows} rows, got {len(v)}")
        width = cols if cols is not None else len(v[0])
        if width == 0:
            self.fail(key, "expected at least one column")
        return np.vstack([self.numbers(r, f"{key}[{i}]", width) for i, r in enumerate(v)])

    def weight(self, doc: dict, key: str, size: int) -> np.ndarray:
        """A precision weight: a list is a diagonal, a nested list a full SPD matrix."""
        name = key.rsplit(".", 1)[-1]
        v = doc.get(name)
        if isinstance(v, list) and v and all(isinstance(r, list) for r in v):
            M = self.matrix(doc, key, size, size)
            if not np.allclose(M, M.T, rtol=1e-12, atol=0.0):
                self.fail(key, "matrix is not symmetric")
            with np.errstate(all="ignore"):
                eig = np.linalg.eigvalsh(0.5 * (M + M.T))
            if not np.all(np.isfinite(eig)) or abs(eig[-1]) > 1e200:
                self.fail(key, "matrix entries are too large")
            if eig[0] <= 1e-14 * max(abs(eig[-1]), 1e-300):
                self.fail(key, f"matrix is not positive definite (smallest eigenvalue {eig[0]:.3g})")
            return 0.5 * (M + M.T)
        diag = self.vector(doc, key, size)
        if np.any(diag <= 0):
            self.fail(key, f"not positive definite: diagonal values must be > 0, got {fmt_values(diag)}")
        return np.diag(diag)


def kind_of(v) -> str:
    """How an error message names a TOML value: ``the number 3``, ``a list of 2``, ``a table``, ..."""
    if isinstance(v, bool):
        return "a boolean"
    if isinstance(v, int) and abs(v) >= 10 ** 20:
        digits = len(str(abs(v)))  # at most the 4300 digits a TOML reader converts
        return f"an integer of {digits} digits"
    if isinstance(v, int | float):
        return f"the number {v}"
    if isinstance(v, str):
        return f"the string {v!r}"
    if isinstance(v, list):
        return f"a list of {len(v)}"
    if isinstance(v, dict):
        return "a table"
    return type(v).__name__


def fmt_values(a: np.ndarray) -> str:
    """``[1, 0.5]``: an array as error messages show it."""
    return "[" + ", ".join(f"{x:g}" for x in a) + "]"


def closest(word: str, options: set[str]) -> str | None:
    """The allowed key an unknown ``word`` was most likely meant to be (None when none is close)."""
    import difflib

    hits = difflib.get_close_matches(word, sorted(options), n=1, cutoff=0.6)
    return hits[0] if hits else None

