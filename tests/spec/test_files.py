"""Reading a spec: never blocks, never unbounded, one resolution rule, defaults that never conflict."""

import os
import stat
import threading
import tomllib

import pytest
import tomli_w

from unigbp_bench import cli
from unigbp_bench.spec import MAX_NESTING, MAX_SPEC_BYTES, SpecError, find_spec, load_spec, parse_spec, shipped_specs


def exp1_doc():
    return tomllib.loads(shipped_specs()["exp1"].read_text())


def _load_within(path, seconds=5.0):
    """load_spec(path) in a thread: (finished in time, the exception it raised or None)."""
    box = {}

    def run():
        try:
            load_spec(path)
            box["err"] = None
        except Exception as e:  # noqa: BLE001 - the test inspects it
            box["err"] = e

    t = threading.Thread(target=run, daemon=True)
    t.start()
    t.join(seconds)
    return not t.is_alive(), box.get("err")


def test_a_fifo_spec_is_refused_at_once(tmp_path):
    fifo = tmp_path / "spec.toml"
    os.mkfifo(fifo)
    done, err = _load_within(fifo)
    assert done, "reading a FIFO blocked"
    assert isinstance(err, SpecError) and "not a regular file" in str(err) and "\n" not in str(err)


def test_dev_zero_and_a_device_node_are_refused(tmp_path):
    done, err = _load_within("/dev/zero")
    assert done and isinstance(err, SpecError) and "not a regular file" in str(err)
    node = tmp_path / "dev.toml"
    try:
        os.mknod(node, 0o666 | stat.S_IFCHR, os.makedev(1, 5))  # /dev/zero's numbers
    except (PermissionError, OSError):
        pytest.skip("cannot create a device node here")
    done, err = _load_within(node)
    assert done and isinstance(err, SpecError) and "not a regular file" in str(err)


def test_a_folder_is_not_a_spec(tmp_path):
    (tmp_path / "d.toml").mkdir()
    with pytest.raises(SpecError, match="d.toml: is a folder"):
        load_spec(tmp_path / "d.toml")


def test_a_file_over_the_size_cap_is_refused_without_reading_it_all(tmp_path):
    big = tmp_path / "big.toml"
    text = tomli_w.dumps(exp1_doc())
    big.write_text(text + "#" * (MAX_SPEC_BYTES + 1 - len(text.encode())) + "\n")
    with pytest.raises(SpecError, match="larger than 1024 KiB"):
        load_spec(big)
    ok = tmp_path / "ok.toml"
    ok.write_text(text + "#" * (MAX_SPEC_BYTES - 1 - len(text.encode())) + "\n")  # exactly at the cap
    assert ok.stat().st_size == MAX_SPEC_BYTES
    assert load_spec(ok).name == "exp1-circles-tracking"


@pytest.mark.parametrize("depth", [MAX_NESTING + 1, 500, 5000])
def test_deep_nesting_is_one_line(tmp_path, depth, capsys):
    f = tmp_path / "deep.toml"
    f.write_text("mode = \"tracking\"\nx = " + "[" * depth + "]" * depth + "\n")
    assert cli.main(["solve", str(f)]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: deep.toml: tables and arrays nested") and err.count("\n") == 1


def test_nesting_depth_counts_containers():
    from unigbp_bench.spec import nesting_depth

    assert nesting_depth({}) == 1 and nesting_depth({"a": 1}) == 1
    assert nesting_depth({"a": [[1], [2, [3]]]}) == 4
    assert nesting_depth(exp1_doc()) == 5  # the document, robots, robots[i], .reference, .center


def test_robot_radius_default_follows_safety_radius():
    doc = exp1_doc()
    del doc["weights"]["robot_radius"]
    assert parse_spec(doc, "x.toml").weights.robot_radius == 0.6  # r* = 1.32: the paper's 0.6 m robots
    doc["weights"]["safety_radius"] = 0.5  # the case: refused before for a key never written
    s = parse_spec(doc, "x.toml")
    assert s.weights.robot_radius == pytest.approx(0.5 / 2.2) and s.weights.robot_radius < 0.5
    doc["weights"]["robot_radius"] = 0.6  # written by the user: still checked
    with pytest.raises(SpecError, match=r"weights.robot_radius: must be smaller than weights.safety_radius \(0.5\)"):
        parse_spec(doc, "x.toml")


@pytest.mark.slow
def test_a_shipped_name_is_never_shadowed_by_a_local_file(tmp_path, monkeypatch, capsys):
    monkeypatch.chdir(tmp_path)
    doc = exp1_doc()
    doc["name"] = "local-impostor"
    (tmp_path / "exp1").write_text(tomli_w.dumps(doc))
    (tmp_path / "exp3").mkdir()  # a study's output folder of the same name
    assert find_spec("exp1") == shipped_specs()["exp1"]
    assert load_spec("exp1").name == "exp1-circles-tracking"
    assert load_spec("exp3").name == "exp3-crossing-lines"
    assert load_spec("./exp1").name == "local-impostor"  # a path, because it looks like one
    (tmp_path / "exp2.toml").write_text(tomli_w.dumps(doc))
    assert load_spec("exp2.toml").name == "local-impostor"  # .toml: a path, and it exists
    assert load_spec("exp1.toml").name == "exp1-circles-tracking"  # no such file here: the shipped one
    # the output names the file used
    assert cli.main(["solve", "exp1", "--max-iters", "1"]) in (0, 1)
    assert f"spec file       {shipped_specs()['exp1']}" in capsys.readouterr().out


def test_a_bare_unknown_name_says_how_to_name_a_file(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(SpecError, match="no shipped spec of that name.*exp1, exp2, exp3.*with a / or ending in .toml"):
        load_spec("myspec")
    (tmp_path / "myspec").write_text("")
    with pytest.raises(SpecError, match=r"write \./myspec"):
        load_spec("myspec")


def test_control_characters_never_reach_the_terminal(tmp_path, capsys):
    doc = exp1_doc()
    doc["name"] = "red\x1b[31m\nfake line"
    f = tmp_path / "ctl.toml"
    f.write_text(tomli_w.dumps(doc))
    assert cli.main(["solve", str(f)]) == 2
    err = capsys.readouterr().err
    assert "name: control characters" in err and "\x1b" not in err and err.count("\n") == 1
    bad = tmp_path / "a\x1b[2Jb\nc.toml"
    assert cli.main(["solve", str(bad)]) == 2
    err = capsys.readouterr().err
    assert "no such file" in err and "\x1b" not in err and err.count("\n") == 1 and "\\x1b[2Jb\\nc.toml" in err


@pytest.mark.slow
def test_a_study_run_twice_into_the_working_folder(tmp_path, monkeypatch, capsys):
    """`study exp3 --out .` makes a folder ./exp3; the second run must still find the shipped exp3."""
    monkeypatch.chdir(tmp_path)
    for _ in range(2):
        assert cli.main(["study", "exp3", "--duration", "0.2", "--out", "."]) == 0
        out = capsys.readouterr().out
        assert f"exp3: spec file {shipped_specs()['exp3']}" in out
    assert (tmp_path / "exp3" / "metrics.md").is_file()
