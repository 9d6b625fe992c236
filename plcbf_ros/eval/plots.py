"""PNG plot of a plcbf-launch run (run.png), time in simulated seconds on every time axis.

Panels: the trajectory with the obstacles; ``selected_policy`` per command with ``intervening`` (the words
of /diagnostics); each input's intervention (u - u_nom) divided by its input box half-width; H_T of the
selected policy beside the true clearance; the speed.
"""
from __future__ import annotations

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STALE_NOMINAL = "13"    # published by the status timer, not in answer to a nominal command


def _floats(text) -> np.ndarray:
    return np.array([float(v) for v in str(text).split(",")])


def command_series(diags: list, input_box=None, dt: float = 0.05) -> dict:
    """Per command answered (diagnostics with 'cmd', status-timer ones left out): its time ``t`` (the
    launcher's ``_t``: the simulated time of the newest state when it arrived; else k dt), selected_policy,
    intervening, H_T of the selected policy, and (u - u_nom) per input divided by the box half-width
    (``input_box`` = (names, lower, upper); None: unscaled). NaN where there was no nominal."""
    cmds = [d for d in diags if "cmd" in d and d.get("status_code") != STALE_NOMINAL]
    m = len(_floats(cmds[0]["cmd"])) if cmds else 0
    half = np.ones(m) if input_box is None else (np.asarray(input_box[2], float) - np.asarray(input_box[1], float)) / 2
    scaled = np.full((len(cmds), m), np.nan)
    for k, d in enumerate(cmds):
        if "nominal" in d:
            scaled[k] = (_floats(d["cmd"]) - _floats(d["nominal"])) / half
    selected = [d.get("selected_policy", "-") for d in cmds]
    H = np.array([float(d.get(f"H.{s}", "nan")) for d, s in zip(cmds, selected)])
    t = np.array([float(d.get("_t", k * dt)) for k, d in enumerate(cmds)])
    return {"t": t, "selected": selected, "intervening": np.array([d.get("intervening") == "True" for d in cmds], bool),
            "H": H, "scaled": scaled, "half_width": half}


def _speed(world, traj):
    names = list(getattr(world, "state_names", []))
    if len(traj) == 0 or not names:
        return None
    if "V" in names:
        return traj[:, names.index("V")]
    idx = [names.index(n) for n in ("vx", "vy", "vz") if n in names]
    return np.linalg.norm(traj[:, idx], axis=1) if idx else None


def plot_run(path, world, traj: np.ndarray, diags: list, selected: list = None, steps=None, clearance=None,
             input_box=None) -> None:
    """``steps``: simulated steps of the run (the tracks of moving obstacles); default len(traj) - 1.
    ``clearance``: the simulator's true clearance per published state; ``input_box``: (names, lower, upper)."""
    dt = float(world.dt)
    fig = plt.figure(figsize=(14, 11))
    grid = fig.add_gridspec(3, 2, height_ratios=[1.25, 1.0, 1.0])
    _trajectory(fig.add_subplot(grid[0, :]), world, traj, steps)
    series = command_series(diags, input_box, dt)
    t_cmd = series["t"]

    ax = fig.add_subplot(grid[1, 0])
    names = sorted(set(series["selected"]))
    if names:
        idx = np.array([names.index(s) for s in series["selected"]])
        on = series["intervening"]
        ax.plot(t_cmd[~on], idx[~on], ".", color="0.5", ms=3, label="intervening False (nominal passed unchanged)")
        ax.plot(t_cmd[on], idx[on], ".", color="tab:red", ms=4, label="intervening True (command changed)")
        every = -(-len(names) // 16)         # at most 16 labels (the quadrotor has up to 65 policies)
        ax.set_yticks(range(0, len(names), every), names[::every], fontsize=8 if every > 1 else None)
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_title("selected_policy (the QP's backup; on a fallback: the policy applied)", fontsize=10)

    ax = fig.add_subplot(grid[1, 1])
    labels = list(input_box[0]) if input_box is not None else [f"u{i}" for i in range(series["scaled"].shape[1])]
    for i, name in enumerate(labels[:series["scaled"].shape[1]]):
        ax.plot(t_cmd, series["scaled"][:, i], lw=1, label=f"{name} (half-width {series['half_width'][i]:.3g})")
    ax.axhline(0.0, color="k", lw=0.5, label="0: nominal unchanged")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("(u - u_nom) / box half-width" if input_box is not None else "u - u_nom (model units)")
    ax.set_title("intervention per input")
    if labels:
        ax.legend(loc="best", fontsize=8)

    ax = fig.add_subplot(grid[2, 0])
    ax.plot(t_cmd, series["H"], "g-", lw=1, label="H_T of selected_policy (left axis)")
    ax.axhline(0.0, color="g", lw=0.8, ls=":", label="H_T = 0 (left axis)")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("H_T (worst case over the horizon)", color="g")
    ax.set_title("certificate and true clearance")
    handles = ax.get_legend_handles_labels()
    if clearance is not None and len(clearance):
        right = ax.twinx()        # clearance spans tens of metres, H_T about one: an axis each
        right.plot(np.arange(len(clearance)) * dt, clearance, "b-", lw=1, label="true clearance (right axis)")
        right.axhline(0.0, color="b", lw=0.8, ls=":", label="clearance = 0: collision (right axis)")
        right.set_ylabel("true clearance [m] (simulator)", color="b")
        more = right.get_legend_handles_labels()
        handles = (handles[0] + more[0], handles[1] + more[1])
    ax.legend(*handles, loc="best", fontsize=8)

    ax = fig.add_subplot(grid[2, 1])
    speed = _speed(world, traj)
    if speed is not None:
        ax.plot(np.arange(len(speed)) * dt, speed, "k-", lw=1, label="speed")
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title("speed")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def _trajectory(ax, world, traj, steps) -> None:
    if hasattr(world, "ice_center"):
        ax.add_patch(plt.Circle(world.ice_center, world.ice_radius, color="lightblue", alpha=0.5, label="ice"))
        for k, y in enumerate((-6.0, 6.0)):
            ax.axhline(y, color="k", lw=1, label="road edge" if k == 0 else None)
    if hasattr(world, "static") and hasattr(world, "dynamic_at"):
        _draw_moving_obstacles(ax, world, len(traj) - 1 if steps is None else int(steps))
    else:
        for k, ob in enumerate(world.obstacles_at(0.0)):
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.4", alpha=0.6, label="obstacle" if k == 0 else None))
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6] + world.robot_radius, color="0.4", fill=False, ls="--",
                                    label="obstacle + robot radius (robot centre stays outside)" if k == 0 else None))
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
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)


def _draw_moving_obstacles(ax, world, steps: int) -> None:
    """Warehouse-style world: static pillars, dynamic obstacles at t = 0 with their velocity and
    the track of their centres over the run (``steps`` steps of world.dt)."""
    for k, ob in enumerate(world.static):
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.35", alpha=0.7, label="pillar" if k == 0 else None))
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6] + world.robot_radius, color="0.35", fill=False, ls="--", lw=0.6,
                                label="pillar + robot radius" if k == 0 else None))
    dyn0 = world.dynamic_at(0.0)
    if len(dyn0):
        steps = max(int(steps), 0)
        track = np.stack([world.dynamic_at(k * world.dt)[:, :2] for k in range(steps + 1)])   # (T, N, 2)
        for j in range(track.shape[1]):
            ax.plot(track[:, j, 0], track[:, j, 1], "-", color="tab:orange", lw=0.4, alpha=0.3,
                    label="dynamic obstacle tracks" if j == 0 else None)
        for k, ob in enumerate(dyn0):
            ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="tab:orange", alpha=0.5,
                                    label="dynamic obstacles (t = 0)" if k == 0 else None))
        ax.quiver(dyn0[:, 0], dyn0[:, 1], dyn0[:, 3], dyn0[:, 4], color="tab:orange", angles="xy",
                  scale_units="xy", scale=0.5, width=0.002, label="obstacle velocity")
