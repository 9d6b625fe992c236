"""PNG plots of a run: trajectory with obstacles, selected policy and intervention over time."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_run(path, world, traj: np.ndarray, diags: list, selected: list) -> None:
    fig = plt.figure(figsize=(14, 7.5))
    grid = fig.add_gridspec(2, 2, height_ratios=[1.2, 1.0])
    axes = [fig.add_subplot(grid[0, :]), fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])]
    ax = axes[0]
    if hasattr(world, "ice_center"):
        ax.add_patch(plt.Circle(world.ice_center, world.ice_radius, color="lightblue", alpha=0.5, label="ice"))
        for y in (-6.0, 6.0):
            ax.axhline(y, color="k", lw=1)
    for ob in world.obstacles_at(0.0):
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.4", alpha=0.6))
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6] + world.robot_radius, color="0.4", fill=False, ls="--"))
    if len(traj):
        ax.plot(traj[:, 0], traj[:, 1], "b-", lw=1.5, label="robot")
        ax.plot(traj[0, 0], traj[0, 1], "go", label="start")
    if hasattr(world, "goal"):
        ax.plot(*world.goal, "r*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory")
    ax.legend(loc="best", fontsize=8)
    names = sorted(set(selected))
    ax = axes[1]
    if selected:
        idx = [names.index(s) for s in selected]
        ax.plot(np.arange(len(idx)), idx, "k.", ms=2)
        ax.set_yticks(range(len(names)), names)
    ax.set_xlabel("command #")
    ax.set_title("selected policy")
    ax = axes[2]
    interv = [float(d["intervention_norm"]) for d in diags if d.get("intervention_norm", "n/a") != "n/a"]
    ax.plot(interv, "m-", lw=1)
    ax.set_xlabel("command #")
    ax.set_ylabel("||u - u_nom|| (model input units)")
    ax.set_title("intervention")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)
