"""The CLI: solve writes the documented arrays, prints the summary, and fails cleanly."""

import numpy as np
import pytest

from unigbp_bench import cli


def test_solve_writes_the_documented_npz(tmp_path, capsys):
    out = tmp_path / "sub" / "exp1.npz"
    assert cli.main(["solve", "exp1", "--solver", "gbp", "--out", str(out)]) == 0
    text = capsys.readouterr().out
    for word in ("iterations", "converged       yes", "final change", "seconds", "min distance"):
        assert word in text
    z = np.load(out)
    assert z["x"].shape == (2, 201, 4) and z["u"].shape == (2, 200, 2)
    assert z["cov_x"].shape == (2, 201, 4, 4) and "r" not in z
    assert bool(z["converged"]) and int(z["iterations"]) >= 1
    assert not list(tmp_path.glob("sub/.*tmp")), "no temporary file left behind"


def test_gbp_and_gtsam_outputs_agree_through_the_cli(tmp_path):
    a, b = tmp_path / "a.npz", tmp_path / "b.npz"
    assert cli.main(["solve", "exp1", "--out", str(a)]) == 0
    assert cli.main(["solve", "exp1", "--solver", "gtsam", "--out", str(b)]) == 0
    za, zb = np.load(a), np.load(b)
    for k in ("x", "u", "cov_x"):
        np.testing.assert_allclose(za[k], zb[k], atol=1e-8)


def test_planning_mode_writes_r_and_reports_min_distance(tmp_path, capsys, swap_spec):
    out = tmp_path / "p.npz"
    spec = swap_spec(30)
    assert cli.main(["solve", str(spec), "--out", str(out)]) == 0
    text = capsys.readouterr().out
    z = np.load(out)
    assert z["r"].shape == (2, 31, 4)
    d = np.linalg.norm(z["x"][0, :, :2] - z["x"][1, :, :2], axis=1).min()
    assert f"min distance    {d:.4f} m" in text
    assert d > 1.2 and abs(float(z["min_distance"]) - d) < 1e-12


def test_unconverged_result_says_so(tmp_path, capsys):
    out = tmp_path / "u.npz"
    assert cli.main(["solve", "exp1", "--schedule", "flood", "--max-iters", "3", "--out", str(out)]) == 1
    captured = capsys.readouterr()
    assert "converged       NO" in captured.out and "converged = False" in captured.out
    assert "not converged after 3 iterations" in captured.err
    assert not bool(np.load(out)["converged"])


@pytest.mark.parametrize("argv,words", [
    (["solve", "exp1", "--max-iters", "0"], "--max-iters: must be >= 1"),
    (["solve", "exp1", "--tol", "abc"], "--tol: expected a number"),
    (["solve", "exp1", "--damping", "1.5"], "--damping: must be in [0, 1)"),
    (["solve", "exp1", "--solver", "ceres"], "invalid choice"),
    (["frobnicate"], "invalid choice"),
])
def test_bad_options_exit_2_on_one_line(argv, words, capsys):
    assert cli.main(argv) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and err.startswith("error: ") and words in err


def test_unwritable_output_is_a_clean_error(tmp_path, capsys):
    blocker = tmp_path / "file"
    blocker.write_text("")
    assert cli.main(["solve", "exp1", "--out", str(blocker / "x.npz")]) == 2
    err = capsys.readouterr().err
    assert err.startswith("error: cannot create folder") and err.count("\n") == 1
