"""Study figures: one colour per controller, one style per robot, a legend in every figure, equal map
axes that are never a strip, the seed named, nothing outside the axes but in a zoom, no warnings."""

import warnings

import matplotlib
import numpy as np
import pytest
from matplotlib.colors import to_rgba

from unigbp_bench.spec import load_spec
from unigbp_bench.studies import figures, verify

matplotlib.use("Agg")
CONTROLLERS = ["gbp", "lqr", "dlqr", "modular", "dlqr-optuna"]


def fake_arrays(spec, K=120, seed=0):
    rng = np.random.default_rng(seed)
    t = spec.dt * np.arange(K + 1)
    R = spec.n_robots
    ref = np.zeros((R, K + 1, 4))
    ref[:, :, 0] = np.cos(0.2 * t) * (3 + np.arange(R))[:, None]
    ref[:, :, 1] = np.sin(0.2 * t) * (3 + np.arange(R))[:, None]
    arrays = {"t": t, "ref": ref}
    for c in CONTROLLERS:
        x = ref + np.cumsum(rng.normal(scale=0.02, size=ref.shape), axis=1)
        arrays.update({f"{c}_x_true": x, f"{c}_u": rng.normal(size=(R, K, 2))})
    return arrays


def line_colors(fig, controller):
    return {to_rgba(ln.get_color()) for ax in fig.axes for ln in ax.get_lines()
            if ln.get_label() == controller or ln.get_label().startswith(controller + ",")}


def has_legend(fig) -> bool:
    return bool(fig.legends) or any(ax.get_legend() is not None for ax in fig.axes)


@pytest.mark.parametrize("name", ["exp1", "exp3"])
def test_figures_are_consistent_and_warning_free(name):
    spec = load_spec(name)
    arrays = fake_arrays(spec)
    with warnings.catch_warnings():
        warnings.simplefilter("error")  # any matplotlib warning fails the test
        with figures.figure_style():
            figs = figures.build_figures(spec, arrays, CONTROLLERS)
        for fig in figs.values():
            fig.canvas.draw()
    assert set(figs) == {"trajectories", "inputs", "error", "distance", "closest_approach"}
    assert list(figs) == figures.figure_stems(spec, arrays, CONTROLLERS)
    seen = {}
    for stem, fig in figs.items():
        assert has_legend(fig), stem
        for ax in fig.axes:
            if not ax.get_visible():
                continue
            if ax.get_label() == "zoom":
                continue  # a zoom clips its lines on purpose
            x0, x1 = sorted(ax.get_xlim())
            y0, y1 = sorted(ax.get_ylim())
            for ln in ax.get_lines():
                xd, yd = (np.asarray(v, float) for v in ln.get_data())
                if ln.get_label().startswith("_") and len(xd) == 2 and xd[0] == 0 and xd[1] == 1:
                    continue  # an axhline: axes coordinates
                assert np.all((xd >= x0) & (xd <= x1) & (yd >= y0) & (yd <= y1)), (stem, ln.get_label())
        if stem in ("trajectories", "closest_approach"):
            assert all(ax.get_aspect() == 1.0 for ax in fig.axes if ax.get_visible())
        assert "seed 0" in " ".join([ax.get_title() for ax in fig.axes] + [fig.get_suptitle()]), stem
        for c in CONTROLLERS:
            cols = line_colors(fig, c)
            if cols:
                seen.setdefault(c, set()).update(cols)
    # one colour per controller across every figure, and no two controllers share one
    assert all(len(v) == 1 for v in seen.values()), seen
    assert len({next(iter(v)) for v in seen.values()}) == len(seen) == len(CONTROLLERS)
    # the threshold lines are black, never a controller's colour
    dist = figs["distance"].axes[0]
    thresholds = [ln for ln in dist.get_lines() if ln.get_label().startswith(("r*", "2 x"))]
    assert len(thresholds) == 2 and all(to_rgba(ln.get_color()) == to_rgba("k") for ln in thresholds)
    # the zoom shows the band around r* that decides safety
    zoom = figs["distance"].axes[1]
    r_star = spec.weights.safety_radius
    np.testing.assert_allclose(zoom.get_ylim(), (r_star - figures.ZOOM_M, r_star + figures.ZOOM_M))
    # one map panel per controller, one line style per robot, the same in every panel
    panels = [ax for ax in figs["trajectories"].axes if ax.get_visible()]
    assert [ax.get_title().split(":")[0] for ax in panels] == CONTROLLERS
    styles = {ln.get_label(): ln.get_linestyle() for ax in panels for ln in ax.get_lines()}
    assert styles["gbp, robot 1"] == styles["lqr, robot 1"] != styles["gbp, robot 2"]
    # coinciding controllers stay visible: each later one is drawn thinner
    widths = [next(ln.get_linewidth() for ln in figs["inputs"].axes[0].get_lines() if ln.get_label() == c)
              for c in CONTROLLERS]
    assert widths == sorted(widths, reverse=True) and len(set(widths)) == len(widths)
    for fig in figs.values():
        matplotlib.pyplot.close(fig)


def test_a_rerun_with_the_same_arrays_draws_nothing(tmp_path, monkeypatch):
    spec = load_spec("exp3")
    arrays = fake_arrays(spec, K=30)
    first = figures.study_figures(spec, arrays, tmp_path, CONTROLLERS[:2])
    stamp = {p: p.stat().st_mtime_ns for p in first}

    def no_drawing(*args, **kwargs):
        raise AssertionError("drew again")

    monkeypatch.setattr(figures, "build_figures", no_drawing)
    assert figures.study_figures(spec, arrays, tmp_path, CONTROLLERS[:2]) == first
    assert {p: p.stat().st_mtime_ns for p in first} == stamp
    arrays["gbp_x_true"] = arrays["gbp_x_true"] + 1e-9  # another run: drawn again
    with pytest.raises(AssertionError, match="drew again"):
        figures.study_figures(spec, arrays, tmp_path, CONTROLLERS[:2])


def test_map_limits_pad_a_thin_scene_about_its_centre():
    pts = np.array([[-5.0, -0.5], [5.0, 0.5]])  # 10 m x 1 m
    (x0, x1), (y0, y1) = figures.map_limits(pts, margin=0.0, min_aspect=0.4)
    assert (x0, x1) == (-5.0, 5.0)
    assert (y0, y1) == pytest.approx((-2.0, 2.0))  # 0.4 x 10 m, centred on y = 0
    (x0, x1), (y0, y1) = figures.map_limits(pts + 1.0, margin=0.1, min_aspect=0.0)
    assert (x0, x1) == pytest.approx((-5.0, 7.0)) and (y0, y1) == pytest.approx((0.4, 1.6))


def test_a_long_thin_scene_is_not_a_strip():
    spec = load_spec("exp3")
    arrays = fake_arrays(spec)
    for c in CONTROLLERS:
        arrays[f"{c}_x_true"][..., 1] *= 0.05  # flatten the paths to a 10 m x 0.5 m scene
    with figures.figure_style():
        fig = figures.build_figures(spec, arrays, CONTROLLERS)["trajectories"]
    fig.canvas.draw()
    for ax in fig.axes:
        if ax.get_visible():
            box = ax.get_window_extent()
            assert box.height >= 0.9 * figures.MIN_ASPECT * box.width
    matplotlib.pyplot.close(fig)


def test_verify_series_keeps_every_point_inside(monkeypatch, tmp_path):
    series = {str(N): 1.87 * 0.5 ** (N / 5) for N in (5, 10, 20, 50, 100, 200, 400)}  # string keys, as cached
    gaps = {"gtsam": {"1e+02": 0.3, "1e+04": 3e-3, "1e+06": 3e-5}, "gbp": {"1e+02": 0.3, "1e+04": 3e-3, "1e+06": 3e-5}}
    claims = [verify.Claim("T2-dlqr-limit", "", "report", 1.87, None, 7, {"max_abs_gain_difference_by_N": series}),
              verify.Claim("T4-joint-gap", "", "report", 0.3, None, 3, {"gap_by_measurement_precision": gaps})]
    captured = []
    monkeypatch.setattr(verify.outputs, "atomic_savefig", lambda fig, path, **kw: captured.append(fig) or path)
    with warnings.catch_warnings():
        warnings.simplefilter("error")
        verify.outputs.series_figure(claims, tmp_path / "s.png")
    ax = captured[0].axes[0]
    (ln,) = [ln for ln in ax.get_lines()]
    xd, yd = ln.get_data()
    assert xd[0] == 5 and ax.get_xlim()[0] < 5 and ax.get_ylim()[1] > 1.87 and ax.get_ylim()[0] < min(yd)
    assert all(a.get_legend() is not None for a in captured[0].axes)
