"""Figures of a closed-loop study, like the paper's Figs. 2-8 (all from ``trajectories.npz`` arrays).

One colour per controller, the same in every figure; on maps one line style per robot; references in
grey; threshold lines in black (dashed r*, dotted 2 x robot radius), never in a controller's colour.
Where controllers coincide (exp1's gbp, lqr and dlqr), the first one is drawn widest and each later one
thinner on top, so that every controller stays visible. Maps have equal axes, start (circle) and end
(square) markers, a dot every ``TICK_S`` seconds along each path and, with two or more robots, a cross
at each robot's position at the closest approach. Every figure names the seed it shows (the studies
draw seed 0) and has its legend outside the data; fonts and resolution (:data:`STYLE`, :data:`DPI`)
are legible on a slide.
"""

from __future__ import annotations

from contextlib import contextmanager
from pathlib import Path

import numpy as np

from unigbp_bench.io import atomic_savefig

#: colour of each controller in every figure (tab10; extra controllers take the remaining ones)
COLORS = {"gbp": "C0", "lqr": "C1", "dlqr": "C2", "modular": "C3", "dlqr-optuna": "C4"}
ROBOT_STYLES = ("-", "--", "-.", ":")
REFERENCE = {"color": "0.55", "lw": 3.0, "alpha": 0.45}
TICK_S = 5.0  # s between time ticks along a path
DPI = 150  # saved resolution (dots per inch)
#: matplotlib settings of every figure the toolkit writes: fonts a projector and a printed page can show
STYLE = {"font.size": 10, "axes.titlesize": 11, "axes.labelsize": 10, "legend.fontsize": 9,
         "xtick.labelsize": 9, "ytick.labelsize": 9, "figure.titlesize": 12}
MIN_ASPECT = 0.35  # a map's shorter side is padded to at least this fraction of its longer one
ZOOM_M = 0.10  # m: the distance figure's zoom shows r* - ZOOM_M .. r* + ZOOM_M around the closest approach
SHOWN_SEED = 0  # the seed whose runs a study's figures draw (the tables give the mean over every seed)


def arrays_digest(arrays: dict) -> str:
    """A content hash of named arrays (names, shapes, dtypes and bytes), for :func:`figures_up_to_date`."""
    import hashlib

    h = hashlib.sha256()
    for k in sorted(arrays):
        a = np.ascontiguousarray(arrays[k])
        h.update(f"{k}:{a.dtype.str}:{a.shape}".encode())
        h.update(a.tobytes())
    return h.hexdigest()


def figures_up_to_date(paths, key_file: Path, key: str) -> bool:
    """Whether every figure in ``paths`` exists and was drawn from inputs with this ``key`` (a
    :func:`unigbp_bench.cache.cache_key`, which also hashes the package source): then a rerun need not
    draw them again."""
    try:
        return all(Path(p).is_file() for p in paths) and Path(key_file).read_text().strip() == key
    except OSError:
        return False


def record_figures(key_file: Path, key: str) -> None:
    """Remember the key the figures were drawn from (see :func:`figures_up_to_date`)."""
    from unigbp_bench.io import atomic_write_text

    atomic_write_text(Path(key_file), key + "\n")


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


@contextmanager
def figure_style():
    """Apply :data:`STYLE` to the figures made inside the block."""
    plt = _plt()
    with plt.rc_context(STYLE):
        yield plt


def controller_color(controller: str, controllers) -> str:
    """The controller's colour: :data:`COLORS`, else the first tab10 colour no listed controller uses."""
    if controller in COLORS:
        return COLORS[controller]
    free = [f"C{i}" for i in range(10) if f"C{i}" not in COLORS.values()]
    extra = [c for c in controllers if c not in COLORS]
    return free[extra.index(controller) % len(free)]


def robot_style(i: int) -> str:
    """Line style of robot i (0-based)."""
    return ROBOT_STYLES[i % len(ROBOT_STYLES)]


def layer_widths(controllers, widest: float = 3.4, thinnest: float = 1.1) -> dict:
    """Line width per controller: the first widest, each later one thinner (drawn on top), so that
    curves that coincide stay visible as nested bands."""
    c = list(controllers)
    if len(c) == 1:
        return {c[0]: 1.8}
    return {name: widest - (widest - thinnest) * i / (len(c) - 1) for i, name in enumerate(c)}


def map_limits(points: np.ndarray, margin: float = 0.06, min_aspect: float = MIN_ASPECT) -> tuple:
    """Axis limits ``((x0, x1), (y0, y1))`` of an equal-axes map holding ``points`` (..., 2) (m): the
    bounding box with a margin, its shorter side padded (about its centre) to at least ``min_aspect``
    of the longer one, so that a long thin scene is not drawn as a strip."""
    p = np.asarray(points, dtype=np.float64).reshape(-1, 2)
    lo, hi = p.min(axis=0), p.max(axis=0)
    span = np.maximum(hi - lo, 1e-9)
    span = span * (1 + 2 * margin)
    span = np.maximum(span, min_aspect * span.max())
    mid = 0.5 * (lo + hi)
    return (mid[0] - span[0] / 2, mid[0] + span[0] / 2), (mid[1] - span[1] / 2, mid[1] + span[1] / 2)


def _path(ax, p, color, ls, label, tick_every, lw=1.4):
    """A path with its end marker and time ticks (the start is drawn once per robot)."""
    ax.plot(p[:, 0], p[:, 1], ls=ls, color=color, lw=lw, label=label)
    ax.plot(p[::tick_every, 0], p[::tick_every, 1], "o", color=color, ms=3.5, ls="none")
    ax.plot(*p[-1], "s", color=color, ms=6, mfc="none")


def _marker_handles(closest: bool) -> tuple[list, list]:
    from matplotlib.lines import Line2D

    handles = [Line2D([], [], marker="o", color="k", mfc="none", ls="none", ms=7),
               Line2D([], [], marker="s", color="k", mfc="none", ls="none"),
               Line2D([], [], marker="o", color="k", ls="none", ms=3.5)]
    labels = ["start", "end", f"every {TICK_S:g} s"]
    if closest:
        handles.append(Line2D([], [], marker="X", color="k", ls="none", ms=8))
        labels.append("positions at the closest approach")
    return handles, labels


def _trajectory_map(plt, spec, arrays, controllers, col, tick):
    """One panel per controller (shared, equal axes): each robot's path over the references."""
    from matplotlib.lines import Line2D

    ref = arrays["ref"]
    R = ref.shape[0]
    ncol = 2 if len(controllers) == 4 else min(len(controllers), 3)
    nrow = -(-len(controllers) // ncol)
    pts = np.concatenate([ref[..., :2].reshape(-1, 2)] + [arrays[f"{c}_x_true"][..., :2].reshape(-1, 2)
                                                          for c in controllers])
    (x0, x1), (y0, y1) = map_limits(pts)
    w = 4.2
    h = max(1.6, w * (y1 - y0) / (x1 - x0)) + 0.7
    legend_h = 0.75  # inches below the panels for the shared legend
    fig, axes = plt.subplots(nrow, ncol, figsize=(w * ncol, h * nrow + 0.5 + legend_h), squeeze=False)
    for ax in axes.ravel()[len(controllers):]:
        ax.set_visible(False)
    for ax, c in zip(axes.ravel()[:len(controllers)], controllers, strict=True):
        x = arrays[f"{c}_x_true"]
        for i in range(R):
            ax.plot(ref[i, :, 0], ref[i, :, 1], ls=robot_style(i), **REFERENCE)
            _path(ax, x[i, :, :2], col[c], robot_style(i), f"{c}, robot {i + 1}", tick, lw=1.8)
            ax.plot(*x[i, 0, :2], "o", color="k", mfc="none", ms=7)
        title = c
        if R > 1:
            k, d = closest_approach(x)
            ax.plot(x[:, k, 0], x[:, k, 1], "X", color="k", ms=8, ls="none")
            title += f": closest {d:.3g} m at t = {arrays['t'][k]:.1f} s"
        ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)", title=title)
        ax.set_aspect("equal", adjustable="box")
    handles = [Line2D([], [], **REFERENCE)] + [Line2D([], [], color="k", ls=robot_style(i)) for i in range(R)]
    labels = ["reference"] + [f"robot {i + 1}" for i in range(R)]
    mh, ml = _marker_handles(R > 1)
    fig.legend(handles + mh, labels + ml, loc="lower center", ncol=-(-len(labels + ml) // 2), frameon=False)
    fig.suptitle(f"{spec.name}: true trajectories, seed {SHOWN_SEED}")
    fig.tight_layout(rect=(0, legend_h / fig.get_figheight(), 1, 1))
    return fig


def build_figures(spec, arrays: dict, controllers) -> dict:
    """The study's figures as ``{file stem: matplotlib Figure}`` (not saved); make them inside
    :func:`figure_style` for the toolkit's fonts."""
    plt = _plt()
    t, ref = arrays["t"], arrays["ref"]
    R, n = ref.shape[0], ref.shape[2]
    controllers = list(controllers)
    col = {c: controller_color(c, controllers) for c in controllers}
    lw = layer_widths(controllers)
    tick = max(1, int(round(TICK_S / spec.dt)))
    seed = f"seed {SHOWN_SEED}"
    figs = {}

    if n >= 2:  # Fig. 2 / 8: trajectories vs reference
        figs["trajectories"] = _trajectory_map(plt, spec, arrays, controllers, col, tick)
    else:  # a scalar state: the path against time
        fig, ax = plt.subplots(figsize=(7.5, 4))
        for i in range(R):
            ax.plot(t, ref[i, :, 0], ls=robot_style(i), label=f"reference, robot {i + 1}", **REFERENCE)
            for c in controllers:
                ax.plot(t, arrays[f"{c}_x_true"][i, :, 0], ls=robot_style(i), color=col[c], lw=lw[c],
                        label=f"{c}, robot {i + 1}")
        ax.set(xlabel="t (s)", ylabel="x", title=f"{spec.name}: true state, {seed}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        figs["trajectories"] = fig

    fig, axes = plt.subplots(R, 1, figsize=(8, 2.3 * R + 0.9), sharex=True, squeeze=False)  # Fig. 3: inputs
    for i in range(R):
        for c in controllers:
            axes[i, 0].plot(t[:-1], np.linalg.norm(arrays[f"{c}_u"][i], axis=1), color=col[c], lw=lw[c], label=c)
        axes[i, 0].set_ylabel(f"|u|, robot {i + 1}\n(m/s²)")
    axes[0, 0].legend(loc="upper left", bbox_to_anchor=(1.01, 1.0))
    axes[-1, 0].set_xlabel("t (s)")
    axes[0, 0].set_title(f"{spec.name}: input magnitude, {seed}")
    figs["inputs"] = fig

    pos = slice(0, min(2, n))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4))  # Fig. 4: instantaneous and cumulative error
    for i in range(R):
        for c in controllers:
            e = np.linalg.norm(arrays[f"{c}_x_true"][i, :, pos] - ref[i, :, pos], axis=1)
            a.plot(t, e, ls=robot_style(i), color=col[c], lw=lw[c], label=f"{c}, robot {i + 1}")
            b.plot(t, np.cumsum(e) * spec.dt, ls=robot_style(i), color=col[c], lw=lw[c], label=f"{c}, robot {i + 1}")
    a.set(xlabel="t (s)", ylabel="|position - reference| (m)", title="error to the reference")
    b.set(xlabel="t (s)", ylabel="cumulative error, IAE (m s)", title="cumulative error to the reference")
    b.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    note = f"{spec.name}, {seed}"
    if spec.mode == "planning" and R > 1:
        note += ": planners leave the reference to keep the robots r* apart (distance.png)"
    fig.suptitle(note)
    fig.tight_layout()
    figs["error"] = fig

    if R > 1:
        figs["distance"] = _distance_figure(plt, spec, arrays, controllers, col, lw, pos)

    if R > 1 and n >= 2 and "gbp" in controllers:
        r_star = spec.weights.safety_radius
        x = arrays["gbp_x_true"]  # Fig. 6: the closest approach with safety discs
        k, dmin = closest_approach(x)
        fig, ax = plt.subplots(figsize=(6.5, 6))
        for r in range(R):
            ax.plot(x[r, :, 0], x[r, :, 1], ls=robot_style(r), color=col["gbp"], lw=1.2, label=f"gbp, robot {r + 1}")
            ax.add_patch(plt.Circle(x[r, k, :2], spec.weights.robot_radius, color="0.4", alpha=0.35,
                                    label="robot radius" if r == 0 else None))
            ax.add_patch(plt.Circle(x[r, k, :2], r_star / 2, color="k", fill=False, ls="--",
                                    label="r* / 2" if r == 0 else None))
        (x0, x1), (y0, y1) = map_limits(x[..., :2])
        ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)")
        ax.set_aspect("equal", adjustable="box")
        ax.set_title(f"GBP closest approach: {dmin:.4g} m at t = {t[k]:.1f} s, {seed}")
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
        figs["closest_approach"] = fig
    return figs


def _distance_figure(plt, spec, arrays, controllers, col, lw, pos):
    """The closest pair's distance against time (Fig. 5 / 7), whole run and zoomed on r*."""
    t = arrays["t"]
    R = arrays["ref"].shape[0]
    r_star, two_r = spec.weights.safety_radius, 2 * spec.weights.robot_radius
    i, j = np.triu_indices(R, 1)
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 4), gridspec_kw={"width_ratios": (3, 2)})
    d = {c: np.linalg.norm(arrays[f"{c}_x_true"][i, :, pos] - arrays[f"{c}_x_true"][j, :, pos], axis=-1).min(axis=0)
         for c in controllers}
    for ax in (a, b):
        for c in controllers:
            ax.plot(t, d[c], color=col[c], lw=lw[c], label=f"{c} (min {d[c].min():.4g} m)")
        ax.axhline(r_star, color="k", ls="--", lw=1, label=f"r* = {r_star:g} m")
        ax.axhline(two_r, color="k", ls=":", lw=1, label=f"2 x robot radius = {two_r:g} m")
        ax.set_xlabel("t (s)")
    a.set(ylabel="distance of the closest pair (m)", title=f"{spec.name}: closest pair, seed {SHOWN_SEED}")
    a.set_ylim(bottom=0)
    near = np.flatnonzero(np.min([d[c] for c in controllers], axis=0) < r_star + ZOOM_M)
    k = int(np.argmin(np.min([d[c] for c in controllers], axis=0)))
    lo, hi = (near.min(), near.max()) if near.size else (k, k)
    pad = max(2, (hi - lo) // 4)
    lo, hi = max(lo - pad, 0), min(hi + pad, len(t) - 1)
    b.set_xlim(t[lo], t[hi])
    b.set_ylim(r_star - ZOOM_M, r_star + ZOOM_M)
    b.set_label("zoom")  # lines run outside this axes on purpose
    b.set_title(f"zoom: r* ± {100 * ZOOM_M:g} cm")
    b.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return fig


def study_figures_current(spec, arrays: dict, folder: Path, controllers) -> bool:
    """Whether ``folder`` holds the study's figures drawn from these inputs by this code."""
    return figures_up_to_date(*_study_figure_files(spec, arrays, Path(folder), controllers))


def _study_figure_files(spec, arrays: dict, folder: Path, controllers):
    """(paths, key file, key) of a study's figures."""
    from unigbp_bench.cache import cache_key

    key = cache_key("study-figures", {"spec": spec.fingerprint(), "controllers": list(controllers),
                                      "arrays": arrays_digest(arrays)})
    paths = [folder / f"{stem}.png" for stem in figure_stems(spec, arrays, controllers)]
    return paths, folder / ".cache" / "figures.key", key


def study_figures(spec, arrays: dict, folder: Path, controllers) -> list[Path]:
    """Write the study's figures into ``folder``; return their paths."""
    folder = Path(folder)
    paths, key_file, key = _study_figure_files(spec, arrays, folder, controllers)
    if figures_up_to_date(paths, key_file, key):
        return paths
    out = []
    with figure_style() as plt:
        figs = build_figures(spec, arrays, list(controllers))
    for stem, fig in figs.items():
        out.append(atomic_savefig(fig, folder / f"{stem}.png", dpi=DPI, bbox_inches="tight"))
        plt.close(fig)
    record_figures(key_file, key)
    return out


def figure_stems(spec, arrays: dict, controllers) -> list[str]:
    """The file stems :func:`build_figures` draws for these inputs, in its order."""
    R, n = arrays["ref"].shape[0], arrays["ref"].shape[2]
    return ["trajectories", "inputs", "error"] + (["distance"] if R > 1 else []) + \
        (["closest_approach"] if R > 1 and n >= 2 and "gbp" in controllers else [])


def closest_approach(x: np.ndarray) -> tuple[int, float]:
    """The step at which two robots come closest, and that distance (m).

    Parameters
    ----------
    x : ndarray, shape (robots, steps, n)
        States; the first two components are the position.

    Returns
    -------
    k : int
        The step of the smallest distance between any two robots (0 for one robot).
    d : float
        That distance (inf for one robot).
    """
    from unigbp_bench.factors import min_pair_distance

    dmin, per_step = min_pair_distance(x[:, :, :2])
    return (int(np.argmin(per_step)), dmin) if x.shape[0] > 1 else (0, dmin)


def _window(sol) -> tuple:
    """(spec, horizon N, start time t0 (s), has plan variables r) of a solution of a compiled graph."""
    lay = sol.graph.get_layout()
    return sol.spec, lay.horizon, lay.t0, "r" in lay.steps


def draw_solution(sol, ax=None, overlay=None):
    """Draw one solved window: each robot's planned path (a dot every ``TICK_S`` s), its reference, its
    start and, for two or more robots, the robots' discs (robot radius; dashed: r*/2) at their closest
    approach.

    Parameters
    ----------
    sol : unigbp_bench.Solution
        A solution of a graph compiled from a spec, with the spec (``sol.spec``: ``api.solve`` sets it).
    ax : matplotlib Axes, optional
        Where to draw (default: a new figure).
    overlay : unigbp_bench.Solution, optional
        A second solution of the same window (e.g. GTSAM's), drawn as thin black dashes over the first.

    Returns
    -------
    matplotlib Axes
    """
    from unigbp_bench.graph import seed_trajectory

    plt = _plt()
    spec, N, t0, has_plan = _window(sol)
    if spec is None:
        raise ValueError("draw_solution needs a solution with its spec (api.solve of a spec, or spec=)")
    if ax is None:
        _, ax = plt.subplots(figsize=(6.5, 5.5))
    x = sol.stack("x")
    R = x.shape[0]
    planning = spec.mode == "planning"
    tick = max(1, int(round(TICK_S / spec.dt)))
    drawn = [x[..., :2].reshape(-1, 2)]
    for i in range(R):
        color = f"C{i}"
        ref = seed_trajectory(spec, i, t0, x[i, 0], N) if planning else \
            spec.robots[i].reference(t0 + spec.dt * np.arange(N + 1))
        drawn.append(ref[:, :2])
        ax.plot(ref[:, 0], ref[:, 1], color="0.6", lw=3, alpha=0.5,
                label=("seed (reference or line to the goal)" if planning else "reference") if i == 0 else None)
        if planning and has_plan:
            r = sol.stack("r")[i]
            ax.plot(r[:, 0], r[:, 1], ":", color=color, lw=1, label="plan r" if i == 0 else None)
        ax.plot(x[i, :, 0], x[i, :, 1], "-", color=color, lw=2, label=f"robot {i + 1}")
        ax.plot(x[i, ::tick, 0], x[i, ::tick, 1], "o", color=color, ms=3.5, ls="none",
                label=f"every {TICK_S:g} s" if i == 0 else None)
        ax.plot(*x[i, 0, :2], "o", color=color, ms=7, mfc="none", label="start" if i == 0 else None)
        if overlay is not None:
            ax.plot(*overlay.stack("x")[i, :, :2].T, "--", color="k", lw=1,
                    label=overlay.solver.split("-")[0].upper() if i == 0 else None)
    title = f"{spec.name}: {sol.solver}, N = {N}"
    if R > 1:
        k, d = closest_approach(x)
        for i in range(R):
            ax.add_patch(plt.Circle(x[i, k, :2], spec.weights.robot_radius, color=f"C{i}", alpha=0.35))
            ax.add_patch(plt.Circle(x[i, k, :2], spec.weights.safety_radius / 2, color=f"C{i}", fill=False,
                                    ls="--"))
            drawn.append(x[i, k, :2] + spec.weights.robot_radius * np.array([[-1, -1], [1, 1]]))
        title += f"\nclosest approach {d:.3f} m at t = {t0 + k * spec.dt:.1f} s (discs: robot radius; dashed: r*/2)"
    (x0, x1), (y0, y1) = map_limits(np.concatenate(drawn))
    ax.set(xlim=(x0, x1), ylim=(y0, y1), xlabel="x (m)", ylabel="y (m)", title=title)
    ax.set_aspect("equal", adjustable="box")
    ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0))
    return ax


def solution_figure(sol, path, overlay=None) -> Path:
    """:func:`draw_solution` (with ``overlay``) saved to ``path`` (format from the suffix), atomically;
    returns the path."""
    with figure_style() as plt:
        ax = draw_solution(sol, overlay=overlay)
    out = atomic_savefig(ax.figure, path, dpi=DPI, bbox_inches="tight")
    plt.close(ax.figure)
    return out
