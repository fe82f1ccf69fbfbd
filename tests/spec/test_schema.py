"""Spec loading: the shipped specs load; every malformed-spec rule is refused on one line naming the key."""

import copy
import dataclasses
import subprocess
import sys
import tomllib

import numpy as np
import pytest
import tomli_w

from unigbp_bench import cli
from unigbp_bench.spec import SpecError, find_spec, load_spec, parse_spec, shipped_specs


def exp1_doc():
    return tomllib.loads(find_spec("exp1").read_text())


def test_shipped_specs_load_and_match_the_paper_geometry():
    assert set(shipped_specs()) >= {"exp1", "exp2", "exp3"}
    assert [load_spec(n).name for n in ("exp1", "exp2", "exp3")] == [
        "exp1-circles-tracking", "exp2-circles-planning", "exp3-crossing-lines"]
    s1 = load_spec("exp1")
    assert (s1.mode, s1.n_robots, s1.dt, s1.horizon, s1.collisions) == ("tracking", 2, 0.1, 200, False)
    np.testing.assert_array_equal(s1.weights.Q, np.diag([10.0, 10, 1, 1]))
    np.testing.assert_array_equal(s1.weights.S, s1.weights.Q)
    assert s1.weights.safety_radius == 1.32
    # docs/model.md#4-reference-trajectories: the circles are not concentric
    np.testing.assert_array_equal(s1.robots[1].reference.center, [-2.0, 2.0])
    s3 = load_spec("exp3")
    assert s3.mode == "planning" and s3.collisions
    np.testing.assert_array_equal(s3.robots[0].start, [6.0, 0.7, 0, 0])


def test_defaults_and_discretisation():
    doc = exp1_doc()
    del doc["weights"]["S"], doc["noise"]
    s = parse_spec(doc, "x.toml")
    np.testing.assert_array_equal(s.weights.S, s.weights.Q)
    assert s.noise.seed == 0 and np.all(s.noise.measurement_std == 0.01)
    A_d = np.eye(4)
    A_d[0, 2] = A_d[1, 3] = 0.1
    np.testing.assert_allclose(s.A_d, A_d)
    np.testing.assert_allclose(s.B_d, 0.1 * np.vstack([np.zeros((2, 2)), np.eye(2)]))
    assert s.solver.schedule == "sweep" and s.solver.tol == 1e-9


def test_the_zero_order_hold_is_the_exact_discretisation():
    """model.discretisation = "zoh": the double integrator's B_d = [dt^2/2 I; dt I] (A_d Euler's); a first-order
    lag dx/dt = -a x + u gives exp(-a dt) and (1 - exp(-a dt)) / a; the default (Euler) hashes as before."""
    doc = exp1_doc()
    euler = parse_spec(doc, "x.toml")
    doc["model"] = {**doc.get("model", {}), "discretisation": "zoh"}
    zoh = parse_spec(doc, "x.toml")
    np.testing.assert_array_equal(zoh.A_d, euler.A_d)
    np.testing.assert_allclose(zoh.B_d, np.vstack([0.005 * np.eye(2), 0.1 * np.eye(2)]), rtol=0, atol=1e-15)
    assert zoh.fingerprint() != euler.fingerprint()
    doc["model"]["discretisation"] = "euler"
    assert parse_spec(doc, "x.toml").fingerprint() == euler.fingerprint()
    a, dt = 3.0, 0.1
    lag = dataclasses.replace(euler, A=np.array([[-a, 0.0], [0.0, -a]]), B=np.eye(2), discretisation="zoh")
    np.testing.assert_allclose(lag.A_d, np.exp(-a * dt) * np.eye(2), rtol=1e-14)
    np.testing.assert_allclose(lag.B_d, (1 - np.exp(-a * dt)) / a * np.eye(2), rtol=1e-14)
    from unigbp_bench.studies.scenarios import scenario_doc

    team = scenario_doc("circle-swap", 4, "gbpplanner")  # gbpplanner's robots follow their plans: the hold
    assert parse_spec(team, "x.toml").discretisation == "zoh"
    team["model"]["discretisation"] = "euler"
    assert parse_spec(team, "x.toml").discretisation == "euler"
    doc["model"]["discretisation"] = "tustin"
    with pytest.raises(SpecError, match="model.discretisation"):
        parse_spec(doc, "x.toml")


def test_references_follow_model_section_4():
    s = load_spec("exp1")
    t = np.array([0.0, 2.5])
    ref = s.robots[0].reference(t)
    ang = 0.2 * t
    np.testing.assert_allclose(ref[:, :2], 5 * np.stack([np.cos(ang), np.sin(ang)], 1))
    np.testing.assert_allclose(ref[:, 2:], 5 * 0.2 * np.stack([-np.sin(ang), np.cos(ang)], 1))
    line = load_spec("exp3").robots[0].reference(np.array([0.0, 10.0, 20.0, 25.0]))
    np.testing.assert_allclose(line[:, :2], [[5, 0.1], [0, 0.1], [-5, 0.1], [-5, 0.1]])
    np.testing.assert_allclose(line[:, 2:], [[-0.5, 0], [-0.5, 0], [0, 0], [0, 0]])


def test_full_matrix_weights_and_linear_model():
    doc = exp1_doc()
    doc["weights"]["Q"] = [[2.0, 0.5, 0, 0], [0.5, 2.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]]
    doc["model"] = {"type": "linear", "A": [[0, 1], [0, 0]], "B": [[0], [1]]}
    doc["weights"]["Q"], doc["weights"]["S"], doc["weights"]["R"] = [1.0, 1.0], [[2, 1], [1, 2]], [1.0]
    for r in doc["robots"]:
        r["start"] = [0.0, 0.0]
        r["reference"] = {"type": "state", "value": [1.0, 0.0]}
    s = parse_spec(doc, "lin.toml")
    assert (s.n, s.m) == (2, 1)
    np.testing.assert_allclose(s.weights.S, [[2, 1], [1, 2]])


def mutate(path, value):
    """A copy of exp1 with the dotted ``path`` set to value (or deleted when value is DELETE)."""
    doc = copy.deepcopy(exp1_doc())
    keys = path.split(".")
    node = doc
    for k in keys[:-1]:
        node = node[int(k)] if isinstance(node, list) else node.setdefault(k, {})
    last = keys[-1]
    if value is DELETE:
        del node[last]
    else:
        node[last] = value
    return doc


DELETE = object()

# (mutation path, new value, the key the message must name, a word of the message)
BAD = [
    ("weights.Q", [10.0, 10.0, 1.0], "weights.Q", "expected 4 values, got 3"),
    ("weights.Q", [10.0, 10.0, 1.0, 0.0], "weights.Q", "positive definite"),
    ("weights.R", [[1.0, 2.0], [2.0, 1.0]], "weights.R", "positive definite"),
    ("weights.S", [[1.0, 2.0, 0, 0], [0, 1.0, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1]], "weights.S", "symmetric"),
    ("weights.Q", "big", "weights.Q", "expected a list"),
    ("weights.R", [1e13, 1.0], "weights.R", "largest eigenvalue must be <= 1e+12"),
    ("weights.sigma_dynamics", 1e-7, "weights.sigma_dynamics", "must be >= 1e-06"),
    ("noise.measurement_std", 1e-8, "noise.measurement_std", "must be >= 1e-06"),
    ("weights.Qq", [1.0], "weights.Qq", "unknown key (did you mean 'Q'?)"),
    ("weights.sigma_dynamics", 0.0, "weights.sigma_dynamics", "> 0"),
    ("weights.sigma_start", -1e-3, "weights.sigma_start", "> 0"),
    ("weights.sigma_collision", float("nan"), "weights.sigma_collision", "finite"),
    ("weights.safety_radius", float("inf"), "weights.safety_radius", "finite"),
    ("weights.robot_radius", 2.0, "weights.robot_radius", "smaller than"),
    ("weights.sigma_reference", True, "weights.sigma_reference", "expected a number"),
    ("time.dt", 0.0, "time.dt", "> 0"),
    ("time.dt", "0.1", "time.dt", "expected a number"),
    ("time.horizon", 0, "time.horizon", ">= 1"),
    ("time.horizon", 2.5, "time.horizon", "expected an integer"),
    ("time.dt", DELETE, "time.dt", "missing"),
    ("time", DELETE, "time", "missing section"),
    ("time.durration", 3.0, "time.durration", "did you mean 'duration'"),
    ("mode", "hover", "mode", "expected one of"),
    ("mode", DELETE, "mode", "missing"),
    ("colour", "red", "colour", "unknown key"),
    ("collisions", "yes", "collisions", "true or false"),
    ("model.type", "unicycle", "model.type", "expected one of"),
    ("model.A", [[0.0]], "model.A", "only allowed"),
    ("noise.measurement_std", [0.1, 0.1], "noise.measurement_std", "expected 4 values"),
    ("noise.measurement_std", 0.0, "noise.measurement_std", "> 0"),
    ("noise.process_std", -0.1, "noise.process_std", ">= 0"),
    ("noise.seed", -1, "noise.seed", ">= 0"),
    ("solver.schedule", "random", "solver.schedule", "expected one of"),
    ("solver.damping", 1.0, "solver.damping", "[0, 1)"),
    ("solver.max_iters", 0, "solver.max_iters", ">= 1"),
    ("robots", [], "robots", "one or more"),
    ("robots", DELETE, "robots", "missing"),
    ("robots.0.start", [5.0, 0.0, 0.0], "robots[0].start", "expected 4 values"),
    ("robots.0.start", [5.0, 0.0, float("nan"), 0.0], "robots[0].start[2]", "finite"),
    ("robots.1.reference", DELETE, "robots[1].reference", "tracking-mode robot needs a reference"),
    ("robots.0.reference.type", "spiral", "robots[0].reference.type", "expected one of"),
    ("robots.0.reference.radius", -5.0, "robots[0].reference.radius", "> 0"),
    ("robots.0.reference.centre", [0.0, 0.0], "robots[0].reference.centre", "did you mean 'center'"),
    ("robots.0.speed", 1.0, "robots[0].speed", "unknown key"),
]


@pytest.mark.parametrize("path,value,key,words", BAD, ids=[f"{b[0]}={b[1]!r}"[:40] for b in BAD])
def test_malformed_spec_is_refused_naming_the_key(path, value, key, words, tmp_path, capsys):
    doc = mutate(path, value)
    with pytest.raises(SpecError) as err:
        parse_spec(doc, "bad.toml")
    assert err.value.key == key
    assert words in str(err.value)
    # through the CLI: exit code 2, one line naming the file and the key, no traceback
    f = tmp_path / "bad.toml"
    f.write_text(tomli_w.dumps(doc))
    assert cli.main(["solve", str(f)]) == 2
    err_text = capsys.readouterr().err
    assert err_text.count("\n") == 1, err_text
    assert err_text.startswith(f"error: bad.toml: {key}: ")
    assert words in err_text


def test_not_toml_and_missing_file(tmp_path, capsys):
    f = tmp_path / "broken.toml"
    f.write_text("mode = \n")
    assert cli.main(["solve", str(f)]) == 2
    assert capsys.readouterr().err.startswith("error: broken.toml: not valid TOML")
    assert cli.main(["solve", str(tmp_path / "nope.toml")]) == 2
    assert "no such file" in capsys.readouterr().err


def test_cli_error_has_no_traceback(tmp_path):
    f = tmp_path / "bad.toml"
    f.write_text(tomli_w.dumps(mutate("weights.Q", [1.0, 2.0, 3.0])))
    p = subprocess.run([sys.executable, "-m", "unigbp_bench.cli", "solve", str(f)], capture_output=True,
                       text=True, cwd=tmp_path)
    assert p.returncode == 2
    assert p.stderr == "error: bad.toml: weights.Q: expected 4 values, got 3\n"
    assert p.stdout == ""
