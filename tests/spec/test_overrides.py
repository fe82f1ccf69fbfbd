"""``--set KEY=VALUE``: overrides of the raw TOML document, validated by the same loader."""

import tomllib

import numpy as np
import pytest

from unigbp_bench import cli
from unigbp_bench.spec import SpecError, apply_overrides, load_spec, parse_override, parse_spec, shipped_specs


def test_overrides_equal_an_edited_file(tmp_path):
    text = shipped_specs()["exp1"].read_text()
    edited = (text.replace("sigma_dynamics = 1e-2", "sigma_dynamics = 1e-4")
              .replace("horizon = 200 ", "horizon = 100 ")
              .replace("start = [5.0, 0.0, 0.0, 0.0]", "start = [0.0, 0.0, 0.0, 0.0]"))
    assert edited.count("1e-4") == 1 and "horizon = 100" in edited
    f = tmp_path / "exp1.toml"
    f.write_text(edited + '\n[solver]\nschedule = "flood"\n')
    by_file = load_spec(f)
    by_set = load_spec("exp1", ["weights.sigma_dynamics=1e-4", "time.horizon=100", "robots[0].start=[0,0,0,0]",
                                "solver.schedule=flood"])
    assert by_set.fingerprint() == by_file.fingerprint()
    assert by_set.weights.sigma_dynamics == 1e-4 and by_set.horizon == 100 and by_set.solver.schedule == "flood"
    np.testing.assert_array_equal(by_set.robots[0].start, [0.0, 0.0, 0.0, 0.0])


def test_values_are_toml():
    assert parse_override("time.horizon=100") == (["time", "horizon"], 100)
    assert parse_override("weights.sigma_dynamics = 1e-4") == (["weights", "sigma_dynamics"], 1e-4)
    assert parse_override("collisions=true") == (["collisions"], True)
    assert parse_override('name="a b"') == (["name"], "a b")
    assert parse_override("robots[1].reference.radius=3") == (["robots", 1, "reference", "radius"], 3)


def test_the_document_is_not_changed_in_place():
    doc = tomllib.loads(shipped_specs()["exp1"].read_text())
    new = apply_overrides(doc, ["time.horizon=7"])
    assert doc["time"]["horizon"] == 200 and new["time"]["horizon"] == 7
    assert parse_spec(new).horizon == 7


@pytest.mark.parametrize("override, key", [
    ("weights.sigma_dynamicz=1e-4", "weights.sigma_dynamicz"),  # unknown key: the loader's message
    ("time.horizon=0", "time.horizon"),  # bad value: the loader's rule
    ("time.horizon=[1,", "time.horizon"),  # not TOML
    ("robots[7].start=[0,0,0,0]", "robots[7]"),  # no such robot
    ("time.dt.x=1", "time.dt.x"),  # through a number
    ("time.horizon", "time.horizon"),  # no value
    ("a..b=1", "a..b"),
])
def test_bad_override_is_one_line_naming_the_key(override, key):
    with pytest.raises(SpecError) as e:
        load_spec("exp1", [override])
    msg = str(e.value)
    assert "\n" not in msg and key in msg and msg.startswith("error: ")


def test_cli_set_exit_2_and_nothing_run(tmp_path, capsys):
    out = tmp_path / "x.npz"
    assert cli.main(["solve", "exp1", "--set", "weights.sigma_dynamics=-1", "--out", str(out)]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "weights.sigma_dynamics" in err and not out.exists()


@pytest.mark.slow
def test_cli_set_on_every_study_exit_2_and_nothing_run(tmp_path, capsys):
    assert cli.main(["study", "all", "--set", "robots[1].start=[0,0,0]", "--out", str(tmp_path / "r")]) == 2
    assert "robots[1].start" in capsys.readouterr().err and not (tmp_path / "r" / "exp1").exists()


def test_cli_set_solves_the_overridden_spec(tmp_path):
    out = tmp_path / "x.npz"
    assert cli.main(["solve", "exp1", "--set", "time.horizon=12", "--set", "robots[0].start=[1,2,0,0]",
                     "--out", str(out)]) == 0
    z = np.load(out)
    assert z["x"].shape == (2, 13, 4)
    np.testing.assert_allclose(z["x"][0, 0], [1, 2, 0, 0], atol=1e-2)  # the start prior has sigma 1e-3
