"""Tables as Markdown, CSV and LaTeX, from one list of rows (dicts with the same keys)."""

from __future__ import annotations

import csv
import io


def _cell(v, digits: int) -> str:
    if isinstance(v, bool):
        return "yes" if v else "no"
    if isinstance(v, float):
        return f"{v:.{digits}g}"
    return str(v)


def markdown(rows: list[dict], digits: int = 4) -> str:
    """A GitHub-flavoured Markdown table."""
    if not rows:
        return "(no rows)\n"
    keys = list(rows[0])
    out = ["| " + " | ".join(keys) + " |", "|" + "|".join("---" for _ in keys) + "|"]
    out += ["| " + " | ".join(_cell(r[k], digits) for k in keys) + " |" for r in rows]
    return "\n".join(out) + "\n"


def csv_text(rows: list[dict]) -> str:
    """CSV with full precision (repr of floats)."""
    buf = io.StringIO()
    if rows:
        w = csv.DictWriter(buf, fieldnames=list(rows[0]), lineterminator="\n")
        w.writeheader()
        w.writerows(rows)
    return buf.getvalue()


def latex(rows: list[dict], digits: int = 4) -> str:
    """A booktabs LaTeX tabular."""
    if not rows:
        return ""
    keys = list(rows[0])

    def esc(s: str) -> str:
        return s.replace("_", r"\_").replace("%", r"\%").replace("&", r"\&")

    out = [r"\begin{tabular}{" + "l" * len(keys) + "}", r"\toprule",
           " & ".join(esc(k) for k in keys) + r" \\", r"\midrule"]
    out += [" & ".join(esc(_cell(r[k], digits)) for k in keys) + r" \\" for r in rows]
    out += [r"\bottomrule", r"\end{tabular}"]
    return "\n".join(out) + "\n"
