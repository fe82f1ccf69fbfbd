"""``unigbp-bench init`` writes starter specs the loader accepts; ``solve --plot`` draws a solution;
incompatible options are refused; every option's help shows its default."""

from __future__ import annotations

import argparse
import re
import warnings

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import cli
from unigbp_bench.spec import DEFAULTS
from unigbp_bench.starter import starter_spec


@pytest.mark.parametrize("mode", ["tracking", "planning"])
def test_init_writes_a_commented_spec_whose_commented_defaults_are_the_loaders(tmp_path, capsys, mode):
    path = tmp_path / "my.toml"
    assert cli.main(["init", "--mode", mode, str(path)]) == 0
    assert "wrote" in capsys.readouterr().out
    text = path.read_text()
    spec = ub.load_spec(path)
    assert spec.mode == mode and spec.n_robots == 2 and spec.name == "my"
    assert text.count("\n#") > 20, "expected a commented starter"
    # uncommenting every commented-out key changes nothing: the comments show the loader's defaults
    uncommented, n = re.subn(r"^# (\w+ = )", r"\1", text, flags=re.M)
    for key in DEFAULTS:  # every optional key is offered (at its default: the fingerprint below)
        section, _, name = key.partition(".")
        if section in ("weights", "noise", "solver"):
            assert re.search(rf"^# {name} = ", text, re.M), key
    assert n >= len([k for k in DEFAULTS if k.split(".")[0] in ("weights", "noise", "solver")])
    other = tmp_path / "all.toml"
    other.write_text(uncommented)
    assert ub.load_spec(other).fingerprint() == spec.fingerprint()


def test_init_refuses_to_overwrite_unless_forced(tmp_path, capsys):
    path = tmp_path / "my.toml"
    path.write_text("keep me")
    assert cli.main(["init", str(path)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and str(path) in err and "--force" in err
    assert path.read_text() == "keep me"
    assert cli.main(["init", "--force", "--mode", "planning", str(path)]) == 0
    assert ub.load_spec(path).mode == "planning"


def test_the_tracking_starter_solves_to_the_gtsam_map():
    import tomllib

    spec = ub.parse_spec(tomllib.loads(starter_spec("tracking")), "my.toml")
    graph = ub.compile_spec(spec)
    gbp, ref = ub.solve(graph, solver="gbp"), ub.solve(graph, solver="gtsam", spec=spec)
    assert gbp.converged
    np.testing.assert_allclose(gbp.values, ref.values, atol=1e-8)


def test_solve_plot_draws_the_paths_and_the_discs_at_the_closest_approach(tmp_path, capsys):
    spec_path, png = tmp_path / "p.toml", tmp_path / "figs" / "p.png"
    assert cli.main(["init", "--mode", "planning", str(spec_path)]) == 0
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        assert cli.main(["solve", str(spec_path), "--plot", str(png)]) == 0
    assert f"plotted         {png}" in capsys.readouterr().out
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"

    import matplotlib

    matplotlib.use("Agg")
    from matplotlib.patches import Circle

    from unigbp_bench.studies.figures import draw_solution

    sol = ub.solve(spec_path)
    x = np.array([[sol.value(i, "x", k) for k in range(41)] for i in range(2)])
    d = np.linalg.norm(x[0, :, :2] - x[1, :, :2], axis=1)  # the independent closest approach
    assert d.min() > 2 * 0.6, "the planned robots do not overlap"
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        ax = draw_solution(sol)
    discs = [p for p in ax.patches if isinstance(p, Circle) and p.get_fill()]
    assert len(discs) == 2
    for i, disc in enumerate(discs):
        np.testing.assert_allclose(disc.center, x[i, np.argmin(d), :2], atol=1e-12)
        assert disc.radius == pytest.approx(0.6)
    paths = [ln for ln in ax.lines if ln.get_label().startswith("robot")]
    for i, ln in enumerate(paths):
        np.testing.assert_allclose(np.column_stack(ln.get_data()), x[i, :, :2])
    assert f"{d.min():.3f} m" in ax.get_title()
    matplotlib.pyplot.close(ax.figure)


@pytest.mark.parametrize("argv, flag", [
    (["solve", "exp1", "--solver", "gbp", "--hard-dynamics"], "--hard-dynamics"),
    (["solve", "exp1", "--hard-dynamics"], "--hard-dynamics"),
    (["solve", "exp1", "--solver", "gtsam", "--schedule", "flood"], "--schedule"),
    (["solve", "exp1", "--solver", "gtsam", "--damping", "0.5"], "--damping"),
    (["solve", "exp1", "--plot", "out.jpg"], "--plot"),
])
def test_options_a_backend_would_ignore_are_refused_in_one_line(tmp_path, monkeypatch, capsys, argv, flag):
    monkeypatch.chdir(tmp_path)
    assert cli.main(argv) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1 and flag in captured.err
    assert list(tmp_path.iterdir()) == []


def _subparsers(parser: argparse.ArgumentParser) -> dict[str, argparse.ArgumentParser]:
    action = next(a for a in parser._actions if isinstance(a, argparse._SubParsersAction))
    return dict(action.choices)


def test_every_option_help_shows_its_default():
    parser = cli.build_parser()
    commands = _subparsers(parser)
    assert {"solve", "init", "verify", "study", "bench", "report"} <= set(commands)
    for name, sub in commands.items():
        text = " ".join(sub.format_help().split())
        for action in sub._actions:
            if not action.option_strings or action.help == argparse.SUPPRESS or isinstance(
                    action, argparse._HelpAction):
                continue
            assert "default" in (action.help or ""), f"{name} {action.option_strings[0]}: no default in its help"
            if action.default not in (None, False):
                assert f"(default: {action.default})" in text, f"{name} {action.option_strings[0]}"
