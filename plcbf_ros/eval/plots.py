"""PNG plots of a run: trajectory with obstacles, selected policy and intervention over time."""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_run(path, world, traj: np.ndarray, diags: list, selected: list, steps=None) -> None:
    """``steps``: simulated steps of the run (the tracks of moving obstacles); default len(traj) - 1."""
    fig = plt.figure(figsize=(14, 7.5))
    grid = fig.add_gridspec(2, 2, height_ratios=[1.2, 1.0])
    axes = [fig.add_subplot(grid[0, :]), fig.add_subplot(grid[1, 0]), fig.add_subplot(grid[1, 1])]
    ax = axes[0]
    if hasattr(world, "ice_center"):
        ax.add_patch(plt.Circle(world.ice_center, world.ice_radius, color="lightblue", alpha=0.5, label="ice"))
        for y in (-6.0, 6.0):
            ax.axhline(y, color="k", lw=1)
    if hasattr(world, "static") and hasattr(world, "dynamic_at"):
        _draw_moving_obstacles(ax, world, len(traj) - 1 if steps is None else int(steps))
    else:
        for ob in world.obstacles_at(0.0):
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.4", alpha=0.6))
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6] + world.robot_radius, color="0.4", fill=False, ls="--"))
    if getattr(world, "waypoints", None) is not None:
        wp = np.asarray(world.waypoints)
        ax.plot(wp[:, 0], wp[:, 1], "k--", lw=0.8, marker="x", ms=6, label="waypoints")
    if len(traj):
        ax.plot(traj[:, 0], traj[:, 1], "b-", lw=1.5, label="robot")
        ax.plot(traj[0, 0], traj[0, 1], "go", label="start")
    if hasattr(world, "goal"):
        ax.plot(*world.goal, "r*", ms=12, label="goal")
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title("trajectory")
    if hasattr(world, "static"):      # square arena: the legend beside it
        ax.legend(loc="upper left", bbox_to_anchor=(1.02, 1.0), fontsize=8)
    else:
        ax.legend(loc="best", fontsize=8)
    names = sorted(set(selected))
    ax = axes[1]
    if selected:
        idx = [names.index(s) for s in selected]
        ax.plot(np.arange(len(idx)), idx, "k.", ms=2)
        every = -(-len(names) // 16)         # at most 16 labels (the quadrotor has up to 65 policies)
        ax.set_yticks(range(0, len(names), every), names[::every], fontsize=8 if every > 1 else None)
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


def _draw_moving_obstacles(ax, world, steps: int) -> None:
    """Warehouse-style world: static pillars, dynamic obstacles at t = 0 with their velocity and
    the track of their centres over the run (``steps`` steps of world.dt)."""
    for ob in world.static:
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.35", alpha=0.7))
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6] + world.robot_radius, color="0.35", fill=False, ls="--", lw=0.6))
    dyn0 = world.dynamic_at(0.0)
    if len(dyn0):
        steps = max(int(steps), 0)
        track = np.stack([world.dynamic_at(k * world.dt)[:, :2] for k in range(steps + 1)])   # (T, N, 2)
        for j in range(track.shape[1]):
            ax.plot(track[:, j, 0], track[:, j, 1], "-", color="tab:orange", lw=0.4, alpha=0.3)
        for k, ob in enumerate(dyn0):
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="tab:orange", alpha=0.5,
                                    label="dynamic obstacles (t = 0)" if k == 0 else None))
        ax.quiver(dyn0[:, 0], dyn0[:, 1], dyn0[:, 3], dyn0[:, 4], color="tab:orange", angles="xy",
                  scale_units="xy", scale=0.5, width=0.002)
