"""Fig. 3-like top view of one warehouse trial: static pillars, dynamic obstacles (sensed / not yet
sensed) at one instant, the sensing disk, waypoints, the PL-CBF and retrace (PCBF) trajectories, and the
PL-CBF candidate rollouts at that instant with the selected one highlighted."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402


def plot_fig3(path, config_dir, seed: int, trial: int, P: int, instant: float | None = None, steps: int = 350,
              sensing_range: float = 13.0):
    """instant: time [s] of the rollout snapshot (default: the step with the largest intervention)."""
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.quadrotor import GOAL, GOAL_RADIUS, WarehouseWorld, WaypointPlanner
    from .trial import filter_for

    world = WarehouseWorld.sampled(np.random.default_rng([seed, trial]), sensing_range=sensing_range)
    filt = filter_for("PL-CBF", f"P={P}", Path(config_dir))
    snaps = []

    def on_step(k, x, info):
        snaps.append((k, np.array(x), filt.rollout_positions(info)[:, :, :2].copy(), int(info.selected),
                      float(info.intervention)))

    ep = run_episode(world, WaypointPlanner(world.waypoints), filt, steps=steps, on_step=on_step)
    base = run_episode(WarehouseWorld.sampled(np.random.default_rng([seed, trial]), sensing_range=sensing_range),
                       WaypointPlanner(world.waypoints),
                       filter_for("PCBF", "retrace", Path(config_dir)), steps=steps)
    if instant is None:
        k_snap = max(snaps, key=lambda s: s[4])[0]
    else:
        k_snap = min(int(round(instant / world.dt)), len(snaps) - 1)
    k, x, rollouts, sel, _ = snaps[k_snap]
    t = k * world.dt
    fig, ax = plt.subplots(figsize=(9, 9))
    for cx, cy, *_rest, r in world.static:
        ax.add_patch(plt.Circle((cx, cy), r, color="0.55", zorder=1))
    dyn = world.dynamic_at(t)
    sensed = world.sensed_mask(x, t)
    for row, seen in zip(dyn, sensed):
        ax.add_patch(plt.Circle((row[0], row[1]), row[6], color="tab:red" if seen else "mistyrose",
                                ec="tab:red", lw=0.8, alpha=0.9 if seen else 0.7, zorder=2))
        if seen:
            ax.arrow(row[0], row[1], row[3], row[4], width=0.15, color="darkred", zorder=3, length_includes_head=True)
    ax.add_patch(plt.Circle((x[0], x[1]), world.sensing_range, fill=False, ls="--", color="tab:red", lw=1,
                            label=f"sensing range {world.sensing_range:g} m (surface distance)"))
    W = world.waypoints
    ax.plot(W[:, 0], W[:, 1], ":", color="0.3", lw=1)
    ax.plot(W[:, 0], W[:, 1], "*", color="gold", mec="k", ms=13, zorder=5, label="waypoints")
    ax.add_patch(plt.Circle(GOAL, GOAL_RADIUS, fill=False, color="green", lw=1))
    for i, ro in enumerate(rollouts):
        if i != sel:
            ax.plot(ro[:, 0], ro[:, 1], "-", color="0.35", lw=0.5, alpha=0.6, zorder=4,
                    label=f"{len(rollouts)} candidate rollouts at t = {t:.2f} s" if i == 0 else None)
    ax.plot(rollouts[sel, :, 0], rollouts[sel, :, 1], "-", color="tab:blue", lw=3.5, zorder=6,
            label=f"selected: {filt.policy_names[sel]}")
    label = "PL-CBF" + ("" if ep.failure is None else f" ({ep.failure})")
    ax.plot(ep.states[:, 0], ep.states[:, 1], "-", color="tab:green", lw=2, zorder=7, label=f"{label} trajectory")
    blabel = "PCBF retrace" + ("" if base.failure is None else f" ({base.failure})")
    ax.plot(base.states[:, 0], base.states[:, 1], "-", color="tab:orange", lw=1.5, zorder=6, label=blabel)
    if base.failure is not None:
        ax.plot(base.states[-1, 0], base.states[-1, 1], "x", color="tab:orange", ms=12, mew=3, zorder=8)
    ax.plot(x[0], x[1], "o", color="tab:green", ms=8, zorder=8)
    span = max(np.ptp(ep.states[:, 0]), np.ptp(ep.states[:, 1]), 30.0)
    cx, cy = ep.states[:, 0].mean(), ep.states[:, 1].mean()
    ax.set_xlim(cx - span / 2 - 15, cx + span / 2 + 15)
    ax.set_ylim(cy - span / 2 - 15, cy + span / 2 + 15)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Warehouse, trial {trial} (seed {seed}), PL-CBF |Pi| = {P + 1}: pillars (grey), dynamic obstacles "
                 f"sensed (red) / not yet sensed (pink)", fontsize=9)
    ax.legend(loc="upper left", fontsize=7)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)
