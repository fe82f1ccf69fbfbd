"""Figures of a closed-loop study, like the paper's Figs. 2-8 (all from ``trajectories.npz`` arrays).

One colour per controller and one line style per robot, the same in every figure; references in
grey; threshold lines in black (dashed r*, dotted 2 x robot radius), never in a controller's colour.
Maps have equal axes, start (circle) and end (square) markers and a dot every ``TICK_S`` seconds
along each path; every axes has a legend.
"""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unigbp_bench.io import atomic_savefig

#: colour of each controller in every figure (tab10; extra controllers take the remaining ones)
COLORS = {"gbp": "C0", "lqr": "C1", "dlqr": "C2", "modular": "C3", "dlqr-optuna": "C4"}
ROBOT_STYLES = ("-", "--", "-.", ":")
REFERENCE = {"color": "0.55", "lw": 3.0, "alpha": 0.45}
TICK_S = 5.0  # s between time ticks along a path


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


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


def _path(ax, p, color, ls, label, tick_every, lw=1.4):
    """A path with its end marker and time ticks (the start is drawn once per robot)."""
    ax.plot(p[:, 0], p[:, 1], ls=ls, color=color, lw=lw, label=label)
    ax.plot(p[::tick_every, 0], p[::tick_every, 1], ".", color=color, ms=4)
    ax.plot(*p[-1], "s", color=color, ms=5, mfc="none")


def build_figures(spec, arrays: dict, controllers) -> dict:
    """The study's figures as ``{file stem: matplotlib Figure}`` (not saved)."""
    plt = _plt()
    from matplotlib.lines import Line2D

    t, ref = arrays["t"], arrays["ref"]
    R, n = ref.shape[0], ref.shape[2]
    col = {c: controller_color(c, controllers) for c in controllers}
    tick = max(1, int(round(TICK_S / spec.dt)))
    figs = {}

    fig, ax = plt.subplots(figsize=(6.5, 6))  # Fig. 2 / 8: trajectories vs reference
    if n >= 2:
        for i in range(R):
            ax.plot(ref[i, :, 0], ref[i, :, 1], ls=robot_style(i), label=f"reference, robot {i + 1}", **REFERENCE)
            for c in controllers:
                _path(ax, arrays[f"{c}_x_true"][i, :, :2], col[c], robot_style(i), f"{c}, robot {i + 1}", tick,
                      lw=2.6 if c == "gbp" else 1.4)  # wider: GBP stays visible under the stacks it is compared with
            ax.plot(*arrays[f"{controllers[0]}_x_true"][i, 0, :2], "o", color="k", mfc="none", ms=7)
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{spec.name}: true trajectories")
    else:  # a scalar state: the path against time
        for i in range(R):
            ax.plot(t, ref[i, :, 0], ls=robot_style(i), label=f"reference, robot {i + 1}", **REFERENCE)
            for c in controllers:
                ax.plot(t, arrays[f"{c}_x_true"][i, :, 0], ls=robot_style(i), color=col[c], label=f"{c}, robot {i + 1}")
        ax.set(xlabel="t (s)", ylabel="x", title=f"{spec.name}: true state")
    handles, labels = ax.get_legend_handles_labels()
    handles += [Line2D([], [], marker="o", color="k", mfc="none", ls="none"),
                Line2D([], [], marker="s", color="k", mfc="none", ls="none"),
                Line2D([], [], marker=".", color="k", ls="none")]
    labels += ["start", "end", f"every {TICK_S:g} s"]
    ax.legend(handles, labels, fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
    ax.margins(0.05)
    figs["trajectories"] = fig

    fig, axes = plt.subplots(R, 1, figsize=(7, 2.4 * R + 0.6), sharex=True, squeeze=False)  # Fig. 3: inputs
    for i in range(R):
        for c in controllers:
            axes[i, 0].plot(t[:-1], np.linalg.norm(arrays[f"{c}_u"][i], axis=1), ls=robot_style(i), color=col[c],
                            label=c)
        axes[i, 0].set_ylabel(f"|u|, robot {i + 1} (m/s²)")
        axes[i, 0].legend(fontsize=7, loc="upper right")
    axes[-1, 0].set_xlabel("t (s)")
    axes[0, 0].set_title(f"{spec.name}: input magnitude")
    figs["inputs"] = fig

    pos = slice(0, min(2, n))
    fig, (a, b) = plt.subplots(1, 2, figsize=(11, 3.8))  # Fig. 4: instantaneous and cumulative error
    for i in range(R):
        for c in controllers:
            e = np.linalg.norm(arrays[f"{c}_x_true"][i, :, pos] - ref[i, :, pos], axis=1)
            a.plot(t, e, ls=robot_style(i), color=col[c], label=f"{c}, robot {i + 1}")
            b.plot(t, np.cumsum(e) * spec.dt, ls=robot_style(i), color=col[c], label=f"{c}, robot {i + 1}")
    a.set(xlabel="t (s)", ylabel="position error (m)", title="instantaneous error")
    b.set(xlabel="t (s)", ylabel="cumulative error, IAE (m s)", title="cumulative error")
    a.legend(fontsize=7)
    b.legend(fontsize=7)
    figs["error"] = fig

    if R > 1:
        r_star, two_r = spec.weights.safety_radius, 2 * spec.weights.robot_radius
        i, j = np.triu_indices(R, 1)
        fig, ax = plt.subplots(figsize=(7, 3.8))  # Fig. 5 / 7: inter-robot distance
        for c in controllers:
            x = arrays[f"{c}_x_true"]
            ax.plot(t, np.linalg.norm(x[i, :, pos] - x[j, :, pos], axis=-1).min(axis=0), color=col[c], label=c)
        ax.axhline(r_star, color="k", ls="--", lw=1, label=f"r* = {r_star:g} m")
        ax.axhline(two_r, color="k", ls=":", lw=1, label=f"2 x robot radius = {two_r:g} m")
        ax.set(xlabel="t (s)", ylabel="min inter-robot distance (m)", title=f"{spec.name}: distance")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
        figs["distance"] = fig

    if R > 1 and n >= 2 and "gbp" in controllers:
        r_star = spec.weights.safety_radius
        i, j = np.triu_indices(R, 1)
        x = arrays["gbp_x_true"]  # Fig. 6: the closest approach with safety discs
        d = np.linalg.norm(x[i, :, pos] - x[j, :, pos], axis=-1).min(axis=0)
        k = int(np.argmin(d))
        fig, ax = plt.subplots(figsize=(6, 6))
        for r in range(R):
            ax.plot(x[r, :, 0], x[r, :, 1], ls=robot_style(r), color=col["gbp"], lw=1, label=f"gbp, robot {r + 1}")
            ax.add_patch(plt.Circle(x[r, k, :2], spec.weights.robot_radius, color="0.4", alpha=0.35,
                                    label="robot radius" if r == 0 else None))
            ax.add_patch(plt.Circle(x[r, k, :2], r_star / 2, color="k", fill=False, ls="--",
                                    label="r* / 2" if r == 0 else None))
        ax.set_aspect("equal", adjustable="datalim")
        ax.set(xlabel="x (m)", ylabel="y (m)")
        ax.set_title(f"GBP closest approach: {d[k]:.4g} m at t = {t[k]:.1f} s")
        ax.legend(fontsize=7, loc="upper left", bbox_to_anchor=(1.02, 1.0))
        ax.margins(0.05)
        figs["closest_approach"] = fig
    return figs


def study_figures(spec, arrays: dict, folder: Path, controllers) -> list[Path]:
    """Write the study's figures into ``folder``; return their paths."""
    plt = _plt()
    out = []
    for stem, fig in build_figures(spec, arrays, list(controllers)).items():
        out.append(atomic_savefig(fig, Path(folder) / f"{stem}.png", dpi=110, bbox_inches="tight"))
        plt.close(fig)
    return out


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


def _window(graph) -> tuple:
    """(spec, horizon N, start time t0 (s), has plan variables r) of a compiled graph (its layout)."""
    lay = graph.get_layout()
    return lay.spec, lay.horizon, lay.t0, "r" in lay.steps


def draw_solution(sol, ax=None):
    """Draw one solved window: each robot's planned path, its reference, start and, for two or more
    robots, the robots' discs (robot radius; dashed: r*/2) at their closest approach.

    Parameters
    ----------
    sol : unigbp_bench.Solution
        A solution of a graph compiled from a spec (``sol.graph.spec``).
    ax : matplotlib Axes, optional
        Where to draw (default: a new figure).

    Returns
    -------
    matplotlib Axes
    """
    from unigbp_bench.graph import seed_trajectory

    plt = _plt()
    spec, N, t0, has_plan = _window(sol.graph)
    if spec is None:
        raise ValueError("draw_solution needs a graph compiled from a spec (compile_spec)")
    if ax is None:
        _, ax = plt.subplots(figsize=(6, 5.5))
    x = sol.stack("x")
    R = x.shape[0]
    planning = spec.mode == "planning"
    for i in range(R):
        color = f"C{i}"
        ref = seed_trajectory(spec, i, t0, x[i, 0], N) if planning else \
            spec.robots[i].reference(t0 + spec.dt * np.arange(N + 1))
        ax.plot(ref[:, 0], ref[:, 1], color="0.6", lw=3, alpha=0.5,
                label=("seed (reference or line to the goal)" if planning else "reference") if i == 0 else None)
        if planning and has_plan:
            r = sol.stack("r")[i]
            ax.plot(r[:, 0], r[:, 1], ":", color=color, lw=1, label="plan r" if i == 0 else None)
        ax.plot(x[i, :, 0], x[i, :, 1], "-", color=color, label=f"robot {i + 1}")
        ax.plot(*x[i, 0, :2], "o", color=color, ms=5)
    title = f"{spec.name}: {sol.solver}, N = {N}"
    if R > 1:
        k, d = closest_approach(x)
        for i in range(R):
            ax.add_patch(plt.Circle(x[i, k, :2], spec.weights.robot_radius, color=f"C{i}", alpha=0.35))
            ax.add_patch(plt.Circle(x[i, k, :2], spec.weights.safety_radius / 2, color=f"C{i}", fill=False,
                                    ls="--"))
        title += f"\nclosest approach {d:.3f} m at t = {t0 + k * spec.dt:.1f} s (discs: robot radius; dashed: r*/2)"
    ax.set_aspect("equal")
    ax.autoscale_view()
    ax.set(xlabel="x (m)", ylabel="y (m)", title=title)
    ax.legend(fontsize=7)
    return ax


def solution_figure(sol, path) -> Path:
    """:func:`draw_solution` saved to ``path`` (format from the suffix), atomically; returns the path."""
    plt = _plt()
    ax = draw_solution(sol)
    out = atomic_savefig(ax.figure, path, dpi=110, bbox_inches="tight")
    plt.close(ax.figure)
    return out
