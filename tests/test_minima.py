"""Energies: `solve` prints the energy of its solution; GBP vs GTSAM says same or different local minimum."""

import re

import numpy as np
import pytest

import unigbp_bench as ub
from unigbp_bench import api, cli
from unigbp_bench.graph import Solution
from unigbp_bench.solvers import solve_gbp, solve_gtsam


def test_solve_prints_the_energy_of_its_solution(tmp_path, capsys):
    """Against the tracking-mode cost written out by hand (start prior, dynamics, effort, tracking; docs/model.md)."""
    out = tmp_path / "x.npz"
    assert cli.main(["solve", "exp1", "--no-covariances", "--out", str(out)]) == 0
    printed = float(re.search(r"^  energy +(\S+)$", capsys.readouterr().out, re.M).group(1))
    spec, z = ub.load_spec("exp1"), np.load(out)
    assert "cov_x" not in z
    w, N = spec.weights, spec.horizon
    total = 0.0
    for i, rob in enumerate(spec.robots):
        x, u = z["x"][i], z["u"][i]
        ref = rob.reference(spec.dt * np.arange(N + 1))
        e = x - ref
        dyn = x[1:] - x[:-1] @ spec.A_d.T - u @ spec.B_d.T
        total += np.sum((x[0] - rob.start) ** 2) / w.sigma_start ** 2 + np.sum(dyn ** 2) / w.sigma_dynamics ** 2
        total += np.einsum("ki,ij,kj->", u, w.R, u) + np.einsum("ki,ij,kj->", e[:-1], w.Q, e[:-1])
        total += e[-1] @ w.S @ e[-1]
    assert abs(printed - 0.5 * total) <= 1e-9 * 0.5 * total


def _swap_spec():
    doc = {"mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 30},
           "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1]},
           "robots": [{"start": [-2.0, 0.2, 0, 0], "goal": [2.0, 0.2]},
                      {"start": [2.0, -0.2, 0, 0], "goal": [-2.0, -0.2]}]}
    return ub.parse_spec(doc, "swap.toml")


def _crossed_seed(g, amplitude=0.6):
    """The seed with robot 1 moved below robot 2 mid-way (they then pass the other way round)."""
    x0, o = g.init.copy(), g.offsets
    for v in range(g.n_variables):
        if g.kind[v] == "x" and 0 < g.step[v] < 30:
            x0[o[v] + 1] += (-amplitude if g.robot[v] == 0 else amplitude) * np.sin(np.pi * g.step[v] / 30)
    return x0


@pytest.mark.slow
def test_two_local_minima_of_one_collision_graph_are_told_apart(dense_gauss_newton):
    """The swap has (at least) two local minima: passing as the references suggest, and crossed over. A
    dense Gauss-Newton from the two seeds finds both (dense gradient ~ 0, Gauss-Newton Hessian positive
    definite); GBP and GTSAM from the spec's seed reach the first, and the comparison calls that the same
    minimum, and the crossed one a different minimum, with both energies."""
    spec = _swap_spec()
    g = ub.compile_spec(spec)
    ref = solve_gtsam(g, spec=spec, covariances=False)
    gbp = solve_gbp(g, covariances=False)
    assert ref.converged and gbp.converged
    assert api.compare_minima(gbp, ref) == (True, "same local minimum")
    x_crossed = dense_gauss_newton(g, _crossed_seed(g))
    x_natural = dense_gauss_newton(g)
    for x in (x_crossed, x_natural):
        H, grad = g.linearised_system(x)
        assert np.abs(grad).max() < 1e-6 * np.abs(H).max() and np.linalg.eigvalsh(H)[0] > 0
    crossed = Solution(g, x_crossed, None, 0, True, 0.0, 0.0, "dense-gauss-newton")
    assert api.compare_minima(ref, Solution(g, x_natural, None, 0, True, 0.0, 0.0, "dense"))[0]
    y_mid = crossed.stack("x")[:, 15, 1], ref.stack("x")[:, 15, 1]
    assert y_mid[0][0] < y_mid[0][1] and y_mid[1][0] > y_mid[1][1], "they pass on opposite sides"
    e_crossed, e_ref = g.energy(x_crossed), g.energy(ref.values)
    assert e_crossed > e_ref + 1.0
    ok, text = api.compare_minima(crossed, ref)
    assert not ok and text == f"different local minima (energies {e_crossed:.6g} vs {e_ref:.6g})"


def test_the_report_row_carries_both_energies_and_the_verdict():
    from unigbp_bench.studies.report import compare

    spec = ub.parse_spec({"mode": "planning", "collisions": True, "time": {"dt": 0.1, "horizon": 30},
                          "weights": {"Q": [10.0, 10, 1, 1], "R": [1.0, 1]},
                          "robots": [{"start": [-2.0, 0.2, 0, 0], "goal": [2.0, 0.2]},
                                     {"start": [2.0, -0.2, 0, 0], "goal": [-2.0, -0.2]}]}, "swap.toml")
    row, gbp, ref = compare(spec)
    assert row["minimum"] == "same local minimum"
    assert row["energy_gbp"] == gbp.graph.energy(gbp.values) and row["energy_gtsam"] == ref.graph.energy(ref.values)
    assert abs(row["energy_gbp"] - row["energy_gtsam"]) < 1e-8 * row["energy_gtsam"]
