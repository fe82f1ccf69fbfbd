"""The bench contract (timings are reported, never asserted: speed is measured by `bench`, not tests)."""

import json

from unigbp_bench import cli
from unigbp_bench.graph import compile_spec, near_pairs
from unigbp_bench.studies.bench import scale_spec


def test_quick_bench_writes_every_field(tmp_path):
    assert cli.main(["bench", "--quick", "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "bench.json").read_text())
    ids = [c["id"] for c in doc["cases"]]
    assert ids == ["linear-200", "scale"]
    for c in doc["cases"]:
        assert {"id", "factors", "variables", "gbp_seconds", "gtsam_seconds", "ratio", "iterations",
                "max_abs_deviation"} <= set(c)
    lin = doc["cases"][0]
    assert set(lin["schedules"]) == {"sweep", "cluster", "flood"}
    for name, row in lin["schedules"].items():  # every schedule reached GTSAM's answer on the tree
        assert row["converged"] and row["max_abs_deviation"] < 1e-6, name
        assert set(row["phases"]) == {"build", "iterate", "unpack"}
    # one exact pass on a tree, for both chain schedules; flooding needs about the chain's diameter
    assert lin["schedules"]["sweep"]["iterations"] == lin["schedules"]["cluster"]["iterations"] == 1
    assert lin["schedules"]["flood"]["iterations"] > 100
    assert lin["best_schedule"] in lin["schedules"] and lin["max_abs_deviation"] < 1e-8
    assert set(lin["gtsam_phases"]) == {"build", "optimize", "unpack"}
    assert 0 < lin["gtsam_optimize_seconds"] < lin["gtsam_seconds"]
    md = (tmp_path / "bench.md").read_text()
    assert (tmp_path / "bench.png").stat().st_size > 0 and "bench.png" in md and "ratio to optimize" in md


def test_spatial_query_keeps_only_near_pairs():
    spec = scale_spec(16)
    g_all = compile_spec(spec)
    import numpy as np

    from unigbp_bench.graph import seed_trajectory

    pos = np.array([seed_trajectory(spec, i) for i in range(16)])[:, :, :2]
    pairs = near_pairs(pos, 2.0)
    # brute force over all pairs and steps
    i, j = np.triu_indices(16, 1)
    d = np.linalg.norm(pos[i, 1:] - pos[j, 1:], axis=-1)
    assert len(pairs) == int(np.sum(d < 2.0))
    g = compile_spec(spec, collision_pairs=pairs)
    col = [b for b in g.batches if b.name == "collision"][0]
    assert len(col) == len(pairs) < sum(len(b) for b in g_all.batches if b.name == "collision")


def test_closed_loop_planning_case_times_both_controllers_in_one_run():
    from unigbp_bench.studies.bench import CLOSED_LOOP_STEPS, closed_loop_planning_case

    assert set(CLOSED_LOOP_STEPS) == {"exp2", "exp3"}
    c = closed_loop_planning_case("exp3", steps=4)
    assert c["id"] == "closed-loop-exp3" and c["steps"] == 4
    for who in ("gbp", "modular"):
        assert 0 < c[f"{who}_seconds_per_step"] < c[f"{who}_wall_seconds"]
        assert c[f"{who}_iterations_per_step"] >= 1  # converged each step: at least one pass
    assert c["gbp_seconds"] == c["gbp_seconds_per_step"] and c["iterations"] == c["gbp_iterations_per_step"]


def test_the_team_window_is_the_circle_swap_a_quarter_way():
    """Every robot on its line a quarter of the travel in (to the control step), moving at the reference
    speed towards the centre; collision factors for exactly the pairs within the comms radius (brute
    force), every step."""
    import numpy as np

    from unigbp_bench.studies import team
    from unigbp_bench.studies.bench import team_window
    from unigbp_bench.studies.comms import SPEED, circle_swap_spec

    spec, g, pos = team_window(8)
    rho = np.linalg.norm(circle_swap_spec(8).robots[0].start[:2])
    t0 = round(0.25 * (2 * rho / SPEED) / spec.dt) * spec.dt
    assert np.allclose(np.linalg.norm(pos, axis=1), rho - SPEED * t0)
    x0 = np.array([g.init[g.offsets[g.id(i, "x", 0)]:g.offsets[g.id(i, "x", 0)] + 4] for i in range(8)])
    assert np.allclose(x0[:, :2], pos) and np.allclose(x0[:, 2:], -SPEED * pos / np.linalg.norm(pos, axis=1)[:, None])
    i, j = np.triu_indices(8, 1)
    near = int(np.sum(np.linalg.norm(pos[i] - pos[j], axis=1) <= team.RADIUS))
    col = [b for b in g.batches if b.name == "collision"][0]
    assert len(col) == near * spec.horizon and spec.horizon == 10
