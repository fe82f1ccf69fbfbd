"""The documentation explains the project by itself: its links resolve, nothing points outside the
repository, the model reference's spec table matches the loader, and the tutorial runs.

``python tests/test_docs.py FOLDER`` runs the tutorial and writes its figures into FOLDER (how the
images in ``docs/tutorial/`` were made).
"""

from __future__ import annotations

import os
import re
import subprocess
import sys
import warnings
from pathlib import Path

import pytest

ROOT = Path(__file__).resolve().parent.parent
DOCS = [ROOT / "README.md", *sorted((ROOT / "docs").glob("*.md"))]
TUTORIAL = ROOT / "docs" / "tutorial.md"

_FENCE = re.compile(r"^```(\w*)\n(.*?)^```", re.S | re.M)


def code_blocks(path: Path, language: str = "python") -> list[str]:
    """The fenced code blocks of one language in a markdown file, in order."""
    return [body for lang, body in _FENCE.findall(path.read_text(encoding="utf-8")) if lang == language]


def run_tutorial(figures: Path) -> dict:
    """Execute the tutorial's python blocks in order in one namespace, figures into ``figures``."""
    os.environ["TUTORIAL_FIGURES"] = str(figures)
    namespace: dict = {"__name__": "tutorial"}
    for i, block in enumerate(code_blocks(TUTORIAL)):
        exec(compile(block, f"{TUTORIAL.name}, python block {i + 1}", "exec"), namespace)  # noqa: S102
    return namespace


# --------------------------------------------------------------------------------------------
# links
# --------------------------------------------------------------------------------------------

_LINK = re.compile(r"!?\[[^\]]*\]\(([^)\s]+)\)")


def github_slug(heading: str) -> str:
    """The anchor GitHub gives a heading: lower case, punctuation dropped, each space a hyphen."""
    text = re.sub(r"[^\w\- ]", "", heading.strip().lower())
    return text.replace(" ", "-")


def anchors(path: Path) -> set[str]:
    """Every anchor of a markdown file: its headings' slugs (duplicates numbered) and explicit ids."""
    text = _FENCE.sub("", path.read_text(encoding="utf-8"))
    seen: dict[str, int] = {}
    out = set(re.findall(r"""<a\s+(?:id|name)=["']([^"']+)["']""", text))
    for heading in re.findall(r"^#{1,6}\s+(.*?)\s*#*\s*$", text, re.M):
        slug = github_slug(heading)
        n = seen.get(slug, 0)
        seen[slug] = n + 1
        out.add(slug if n == 0 else f"{slug}-{n}")
    return out


def relative_links(path: Path) -> list[str]:
    """Link and image targets of a markdown file outside code, except web and mail addresses."""
    text = _FENCE.sub("", path.read_text(encoding="utf-8"))
    text = re.sub(r"`[^`\n]*`", "", text)
    return [t for t in _LINK.findall(text) if not re.match(r"[a-z][a-z0-9+.-]*:", t)]


def broken_links(path: Path) -> list[str]:
    bad = []
    for target in relative_links(path):
        file_part, _, anchor = target.partition("#")
        dest = (path.parent / file_part).resolve() if file_part else path
        if ROOT not in dest.parents and dest != ROOT:
            bad.append(f"{target} (outside the repository)")
        elif not dest.exists():
            bad.append(f"{target} (no such file)")
        elif anchor and (dest.suffix != ".md" or anchor not in anchors(dest)):
            bad.append(f"{target} (no heading with anchor #{anchor} in {dest.name})")
    return bad


@pytest.mark.parametrize("doc", DOCS, ids=lambda p: str(p.relative_to(ROOT)))
def test_every_relative_link_resolves(doc):
    assert relative_links(doc) or doc.name not in ("README.md", "tutorial.md"), "expected links to check"
    assert broken_links(doc) == []


def test_the_link_checker_sees_a_broken_anchor_and_a_missing_file(tmp_path, monkeypatch):
    monkeypatch.setattr(sys.modules[__name__], "ROOT", tmp_path)
    (tmp_path / "b.md").write_text("# Title\n\n## 3. Factors, and more\n")
    a = tmp_path / "a.md"
    a.write_text("[ok](b.md#3-factors-and-more) [bad](b.md#3-factors) [gone](c.md) `[code](x.md)` "
                 "[web](https://example.org/x.md) [self](#top)\n<a id=\"top\"></a>\n")
    assert broken_links(a) == ["b.md#3-factors (no heading with anchor #3-factors in b.md)",
                               "c.md (no such file)"]


def tracked_files() -> list[Path]:
    try:
        out = subprocess.run(["git", "-C", str(ROOT), "ls-files", "-z"], capture_output=True, check=True)
    except (OSError, subprocess.CalledProcessError):
        pytest.skip("not a git checkout")
    return [ROOT / p for p in out.stdout.decode().split("\0") if p]


def test_no_tracked_file_points_outside_the_repository():
    # spelled so that this file does not match itself: the shared folder, and the contract the
    # project's own docs/model.md replaces
    outside = ["/".join(("..", "shared")), ".".join(("MODEL", "md"))]
    hits = []
    for f in tracked_files():
        if f.is_file() and f.suffix in (".py", ".md", ".toml", ".txt", ".cfg", ""):
            text = f.read_text(encoding="utf-8", errors="replace")
            hits += [f"{f.relative_to(ROOT)}: {word}" for word in outside if word in text]
    assert hits == []


def test_every_pointer_into_the_model_reference_resolves():
    """Code and outputs cite ``docs/model.md#<anchor>`` or ``docs/model.md section <N>``: each must exist."""
    model = ROOT / "docs" / "model.md"
    known = anchors(model)
    sections = set(re.findall(r"^## (\d+)\. ", model.read_text(encoding="utf-8"), re.M))
    bad, seen = [], 0
    for f in tracked_files():
        if not f.is_file() or f.suffix not in (".py", ".md", ".toml"):
            continue
        text = f.read_text(encoding="utf-8", errors="replace")
        for anchor in re.findall(r"docs/model\.md#([\w-]+)", text):
            seen += 1
            if anchor not in known:
                bad.append(f"{f.relative_to(ROOT)}: docs/model.md#{anchor}")
        for first, last in re.findall(r"docs/model\.md,? sections? (\d+)(?:-(\d+))?", text):
            seen += 1
            for n in range(int(first), int(last or first) + 1):
                if str(n) not in sections:
                    bad.append(f"{f.relative_to(ROOT)}: docs/model.md section {n}")
    assert seen > 10 and bad == []


# --------------------------------------------------------------------------------------------
# the spec table of docs/model.md against the loader
# --------------------------------------------------------------------------------------------


def spec_table() -> dict[str, tuple[str, str]]:
    """key -> (required, default) from the table of docs/model.md section 8."""
    text = (ROOT / "docs" / "model.md").read_text(encoding="utf-8")
    section = text.split("## 8. The spec file", 1)[1].split("\n## ", 1)[0]
    rows = {}
    for line in section.splitlines():
        cells = [c.strip() for c in line.strip().strip("|").split("|")]
        if line.startswith("| `") and len(cells) == 4:
            rows[cells[0].strip("`")] = (cells[1], cells[2].replace("`", ""))
    return rows


def minimal_doc() -> dict:
    return {"mode": "tracking", "time": {"dt": 0.1, "horizon": 5},
            "weights": {"Q": [1.0, 1.0, 1.0, 1.0], "R": [1.0, 1.0]},
            "robots": [{"start": [0.0, 0.0, 0.0, 0.0], "reference": {"type": "state", "value": [0.0] * 4}}]}


def _table_for(doc: dict, key: str) -> tuple[dict, str]:
    """The TOML table holding a dotted key of the table (``robots[i].x`` -> the first robot), and its name."""
    parts = key.replace("robots[i]", "robots").split(".")
    table = doc
    for p in parts[:-1]:
        table = table["robots"][0] if p == "robots" else table.setdefault(p, {})
    return table, parts[-1]


def test_the_spec_table_lists_every_default_with_its_value():
    from unigbp_bench.spec import DEFAULTS, parse_spec

    rows = spec_table()
    assert len(rows) > 30
    spec = parse_spec(minimal_doc(), "minimal.toml")
    for key, value in DEFAULTS.items():
        assert key in rows, f"docs/model.md section 8: add the key {key} (default {value!r})"
        required, cell = rows[key]
        assert required == "no", key
        if isinstance(value, bool):
            assert cell == str(value).lower(), key
        elif isinstance(value, str):
            assert value in cell.strip('"'), f"{key}: the table says {cell!r}, the loader {value!r}"
        else:
            assert float(cell) == value, f"{key}: the table says {cell}, the loader {value!r}"
        section, _, name = key.partition(".")
        holder = {"weights": spec.weights, "noise": spec.noise, "solver": spec.solver}.get(section)
        if holder is not None and not isinstance(value, str):  # what a spec without the key gets
            loaded = getattr(holder, name)
            assert (loaded == value).all() if hasattr(loaded, "shape") else loaded == value, key


def test_every_key_of_the_table_is_a_key_the_loader_knows():
    from unigbp_bench.spec import SpecError, parse_spec

    for key in spec_table():
        doc = minimal_doc()
        table, name = _table_for(doc, key)
        table[name] = "probe"
        try:
            parse_spec(doc, "probe.toml")
        except SpecError as e:
            assert "unknown key" not in e.message, f"docs/model.md lists {key}, the loader refuses it: {e}"


def test_the_required_keys_are_required():
    from unigbp_bench.spec import SpecError, parse_spec

    required = [k for k, (req, _) in spec_table().items() if req == "yes"]
    assert set(required) == {"mode", "time.dt", "time.horizon", "weights.Q", "weights.R", "robots[i].start"}
    for key in required:
        doc = minimal_doc()
        table, name = _table_for(doc, key)
        del table[name]
        with pytest.raises(SpecError) as err:
            parse_spec(doc, "probe.toml")
        assert err.value.key == key.replace("[i]", "[0]") and "missing" in err.value.message


def test_each_option_has_one_meaning_shown_by_the_starter_and_the_cli():
    """The field metadata (spec model and settings classes) is the one home of an option's meaning: the starter
    spec's comment and ``solve --help`` show that text, and the docs table lists the option."""
    from unigbp_bench import cli
    from unigbp_bench.settings import GBPSettings, help_of
    from unigbp_bench.spec import DEFAULTS, MEANINGS
    from unigbp_bench.starter import starter_spec

    rows = spec_table()
    text = starter_spec("tracking") + starter_spec("planning")
    shown = 0
    for key in DEFAULTS:
        table, _, name = key.partition(".")
        if table in ("weights", "noise", "solver") and name != "S":
            assert f"# {MEANINGS[key]}" in text, key
            shown += 1
        assert key in rows
    assert shown >= 15
    solve = next(a for a in cli.build_parser()._subparsers._group_actions[0].choices.items() if a[0] == "solve")[1]
    helps = " ".join(" ".join((a.help or "").split()) for a in solve._actions)
    for name in ("schedule", "damping"):
        assert help_of(GBPSettings, name) in helps, name


# --------------------------------------------------------------------------------------------
# the public API's docstrings
# --------------------------------------------------------------------------------------------


def test_the_public_api_is_documented_and_its_examples_run():
    import doctest

    import unigbp_bench as ub
    from unigbp_bench import api

    for obj in (ub.load_spec, ub.compile_spec, api.solve, ub.Solution):
        doc = obj.__doc__ or ""
        assert "Parameters" in doc or "Attributes" in doc, obj.__name__
    assert ub.solve.__doc__ == api.solve.__doc__, "help(ub.solve) shows the full docstring"
    finder, runner = doctest.DocTestFinder(recurse=False), doctest.DocTestRunner(optionflags=doctest.ELLIPSIS)
    examples = 0
    for obj in (ub.load_spec, ub.compile_spec, api.solve):
        for test in finder.find(obj, obj.__name__, globs={}):
            examples += len(test.examples)
            runner.run(test)
    assert examples >= 6 and runner.failures == 0


# --------------------------------------------------------------------------------------------
# the tutorial
# --------------------------------------------------------------------------------------------


@pytest.mark.slow
def test_the_tutorial_runs_and_draws_every_figure_it_shows(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with warnings.catch_warnings():
        warnings.simplefilter("error", UserWarning)  # matplotlib's (missing glyphs, bad layouts)
        ns = run_tutorial(tmp_path / "figures")
    shown = re.findall(r"!\[[^\]]*\]\(tutorial/([^)]+)\)", TUTORIAL.read_text(encoding="utf-8"))
    steps = re.findall(r"^## Step (\d+)\.", TUTORIAL.read_text(encoding="utf-8"), re.M)
    assert len(steps) == 8 and all(f"step{n}_graph.png" in shown for n in steps)  # a factor graph per step
    assert sorted(p.name for p in (tmp_path / "figures").iterdir()) == sorted(shown)
    # the numbers the prose quotes
    assert abs(ns["mean_gbp"][2] - 3.409091) < 1e-6 and abs(ns["var_gbp"][2] - 0.409091) < 1e-6
    assert ns["to_variable"][(1, 1)] == pytest.approx((1.6, 0.8))


@pytest.mark.slow
def test_every_tutorial_step_runs_alone(tmp_path, monkeypatch):
    """A teacher can run one step: the first block (imports and helpers), then that step's blocks only."""
    monkeypatch.chdir(tmp_path)
    monkeypatch.setenv("TUTORIAL_FIGURES", str(tmp_path))
    parts = re.split(r"^## (Step \d+)\..*$", TUTORIAL.read_text(encoding="utf-8"), flags=re.M)
    (first,) = [b for lang, b in _FENCE.findall(parts[0]) if lang == "python"]
    for step, body in zip(parts[1::2], parts[2::2], strict=True):
        namespace: dict = {"__name__": "tutorial"}
        exec(compile(first, "tutorial.md, first block", "exec"), namespace)  # noqa: S102
        for i, block in enumerate(b for lang, b in _FENCE.findall(body) if lang == "python"):
            exec(compile(block, f"tutorial.md, {step}, block {i + 1}", "exec"), namespace)  # noqa: S102


if __name__ == "__main__":
    run_tutorial(Path(sys.argv[1] if len(sys.argv) > 1 else "tutorial-figures"))
