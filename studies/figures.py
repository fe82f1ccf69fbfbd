"""Figures of a closed-loop study, like the paper's Figs. 2-8 (all from ``trajectories.npz`` arrays)."""

from __future__ import annotations

from pathlib import Path

import numpy as np

from unigbp_bench.io import atomic_savefig


def _plt():
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    return plt


STYLE = {"gbp": "-", "lqr": "--", "dlqr": ":"}


def study_figures(spec, arrays: dict, folder: Path, controllers) -> list[Path]:
    """Write the study's figures into ``folder``; return their paths."""
    plt = _plt()
    t, ref = arrays["t"], arrays["ref"]
    R = ref.shape[0]
    colors = [f"C{i}" for i in range(R)]
    out = []

    fig, ax = plt.subplots(figsize=(6, 5.5))  # Fig. 2 / 8: trajectories vs reference
    for i in range(R):
        ax.plot(ref[i, :, 0], ref[i, :, 1], color="0.6", lw=3, alpha=0.5, label="reference" if i == 0 else None)
        for c in controllers:
            x = arrays[f"{c}_x_true"][i]
            ax.plot(x[:, 0], x[:, 1], STYLE.get(c, "-"), color=colors[i], label=f"robot {i + 1} {c}")
    ax.set_aspect("equal")
    ax.set(xlabel="x (m)", ylabel="y (m)", title=f"{spec.name}: true trajectories")
    ax.legend(fontsize=7)
    out.append(atomic_savefig(fig, folder / "trajectories.png", dpi=110, bbox_inches="tight"))
    plt.close(fig)

    fig, axes = plt.subplots(R, 1, figsize=(7, 2.4 * R), sharex=True, squeeze=False)  # Fig. 3: inputs
    for i in range(R):
        for c in controllers:
            u = arrays[f"{c}_u"][i]
            axes[i, 0].plot(t[:-1], np.linalg.norm(u, axis=1), STYLE.get(c, "-"), label=c)
        axes[i, 0].set_ylabel(f"|u| robot {i + 1} (m/s²)")
        axes[i, 0].legend(fontsize=7)
    axes[-1, 0].set_xlabel("t (s)")
    axes[0, 0].set_title(f"{spec.name}: input magnitude")
    out.append(atomic_savefig(fig, folder / "inputs.png", dpi=110, bbox_inches="tight"))
    plt.close(fig)

    fig, (a, b) = plt.subplots(1, 2, figsize=(10, 3.5))  # Fig. 4: instantaneous and cumulative error
    for i in range(R):
        for c in controllers:
            e = np.linalg.norm(arrays[f"{c}_x_true"][i, :, :2] - ref[i, :, :2], axis=1)
            a.plot(t, e, STYLE.get(c, "-"), color=colors[i], label=f"robot {i + 1} {c}")
            b.plot(t, np.cumsum(e) * spec.dt, STYLE.get(c, "-"), color=colors[i])
    a.set(xlabel="t (s)", ylabel="position error (m)", title="instantaneous error")
    b.set(xlabel="t (s)", ylabel="cumulative error, IAE (m s)", title="cumulative error")
    a.legend(fontsize=7)
    out.append(atomic_savefig(fig, folder / "error.png", dpi=110, bbox_inches="tight"))
    plt.close(fig)

    if R > 1:
        r_star, two_r = spec.weights.safety_radius, 2 * spec.weights.robot_radius
        fig, ax = plt.subplots(figsize=(7, 3.5))  # Fig. 5 / 7: inter-robot distance
        i, j = np.triu_indices(R, 1)
        for c in controllers:
            x = arrays[f"{c}_x_true"]
            d = np.linalg.norm(x[i, :, :2] - x[j, :, :2], axis=-1).min(axis=0)
            ax.plot(t, d, STYLE.get(c, "-"), label=c)
        ax.axhline(r_star, color="orange", lw=1, label=f"r* = {r_star:g} m")
        ax.axhline(two_r, color="red", lw=1, label=f"2 x robot radius = {two_r:g} m")
        ax.set(xlabel="t (s)", ylabel="min inter-robot distance (m)", title=f"{spec.name}: distance")
        ax.set_ylim(bottom=0)
        ax.legend(fontsize=7)
        out.append(atomic_savefig(fig, folder / "distance.png", dpi=110, bbox_inches="tight"))
        plt.close(fig)

        x = arrays["gbp_x_true"]  # Fig. 6: the closest approach with safety discs
        d = np.linalg.norm(x[i, :, :2] - x[j, :, :2], axis=-1).min(axis=0)
        k = int(np.argmin(d))
        fig, ax = plt.subplots(figsize=(5.5, 5.5))
        for r in range(R):
            ax.plot(x[r, :, 0], x[r, :, 1], color=colors[r], lw=1)
            ax.add_patch(plt.Circle(x[r, k, :2], spec.weights.robot_radius, color=colors[r], alpha=0.4))
            ax.add_patch(plt.Circle(x[r, k, :2], r_star / 2, color=colors[r], fill=False, ls="--"))
        ax.set_aspect("equal")
        ax.set(xlabel="x (m)", ylabel="y (m)",
               title=f"GBP closest approach: {d[k]:.3f} m at t = {t[k]:.1f} s\n(discs: robot radius; dashed: r*/2)")
        out.append(atomic_savefig(fig, folder / "closest_approach.png", dpi=110, bbox_inches="tight"))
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
