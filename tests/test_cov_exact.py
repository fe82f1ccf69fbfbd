"""Loopy-graph covariances are flagged: cov_exact in the npz, a line in `solve`'s summary."""

import dataclasses

import numpy as np

from unigbp_bench import api, cli
from unigbp_bench.spec import load_spec


def test_gbp_covariances_on_a_loopy_graph_are_flagged(tmp_path):
    spec = dataclasses.replace(load_spec("exp3"), horizon=15)
    graph = api.as_graph(spec)
    assert not graph.is_tree()  # the collision factors close cycles between the two robots' chains
    gbp, gtsam = api.solve(graph, solver="gbp"), api.solve(graph, solver="gtsam", spec=spec)
    z = np.load(api.write_npz(gbp, tmp_path / "gbp.npz"))
    assert z["cov_exact"].item() is False and "approximate" in api.summary(gbp)
    assert np.load(api.write_npz(gtsam, tmp_path / "gtsam.npz"))["cov_exact"].item() is True
    # (how far off such variances can be where hinges are active is the T0-covariances-loopy row of verify)


def test_tree_covariances_are_exact(tmp_path, capsys):
    out = tmp_path / "exp1.npz"
    assert cli.main(["solve", "exp1", "--out", str(out)]) == 0
    assert "covariances     exact" in capsys.readouterr().out
    assert np.load(out)["cov_exact"].item() is True
