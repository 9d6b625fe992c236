"""Fig. 2-like plot: road, ice patch, obstacles, each method's trajectory on one layout, and the
PL-CBF candidate rollouts at the instant the car is nearest x = 60 m (selected one highlighted)."""
from __future__ import annotations

from pathlib import Path

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

# Fig. 2 of the paper: the four single-fallback baselines with the left lane change, and PL-CBF
FIG2 = (("MPS", "left"), ("gatekeeper", "left"), ("Backup CBF", "left"), ("PCBF", "left"), ("PL-CBF", "library"))
COLORS = {"PL-CBF:library": "tab:green", "MPS:left": "tab:red", "gatekeeper:left": "tab:brown",
          "Backup CBF:left": "tab:purple", "PCBF:left": "tab:orange"}


def plot_trial(path, config_dir, seed: int, trial: int, v_ref: float, planner: str, x_snapshot: float = 60.0):
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.highway import LANES, ROAD_HALF_WIDTH, HighwayWorld, sample_layout
    from .trial import filter_for, planner as make_planner, set_v_ref

    layout = sample_layout(np.random.default_rng([seed, trial]))
    fig, ax = plt.subplots(figsize=(14, 3.6))
    world = HighwayWorld(obstacles=layout, v0=v_ref)
    ax.add_patch(plt.Circle(world.ice_center, world.ice_radius, color="lightblue", alpha=0.6, label="black ice (mu 0.25)"))
    for y in (-ROAD_HALF_WIDTH, ROAD_HALF_WIDTH):
        ax.axhline(y, color="k", lw=1.5)
    for y in (-2.0, 2.0):
        ax.axhline(y, color="0.6", lw=0.8, ls="--")
    for ob in layout:
        ax.add_patch(plt.Circle((ob[0], ob[1]), ob[6], color="0.3"))
    snap = {}
    for method, fallback in FIG2:
        filt = filter_for(method, fallback, Path(config_dir))
        filt.reset()
        set_v_ref(filt, v_ref)
        world = HighwayWorld(obstacles=layout, v0=v_ref)
        best = {"d": np.inf}

        def on_step(k, x, info, best=best, names=filt.policy_names):
            d = abs(x[0] - x_snapshot)
            if method == "PL-CBF" and d < best["d"]:
                best.update(d=d, rollouts=np.asarray(info.rollouts), selected=int(info.selected), names=names)

        ep = run_episode(world, make_planner(v_ref, planner), filt, steps=280, on_step=on_step)
        key = f"{method}:{fallback}"
        label = f"{method} ({fallback})" + ("" if ep.failure is None else f": {ep.failure}")
        ax.plot(ep.states[:, 0], ep.states[:, 1], color=COLORS[key], lw=2.5 if method == "PL-CBF" else 1.2, label=label,
                zorder=6 if method == "PL-CBF" else 3)
        if ep.failure is not None:
            ax.plot(ep.states[-1, 0], ep.states[-1, 1], "x", color=COLORS[key], ms=10, mew=2)
        if "rollouts" in best:
            snap = best
    if snap:
        for i, ro in enumerate(snap["rollouts"]):
            sel = i == snap["selected"]
            ax.plot(ro[:, 0], ro[:, 1], ls="-" if sel else "--", color="lime" if sel else "0.45", lw=2.5 if sel else 1,
                    label=f"rollouts at x~{x_snapshot:.0f} m (selected: {snap['names'][snap['selected']]})" if i == 0 else None)
    ax.set_xlim(0, 145)
    ax.set_ylim(-ROAD_HALF_WIDTH - 1, ROAD_HALF_WIDTH + 1)
    ax.set_aspect("equal")
    ax.set_xlabel("x [m]")
    ax.set_ylabel("y [m]")
    ax.set_title(f"Highway with black ice, layout {trial} (seed {seed}), v_ref = {v_ref} m/s, lanes {LANES}")
    # below the road, so it never hides the failures near the ice patch
    ax.legend(loc="upper center", bbox_to_anchor=(0.5, -0.32), fontsize=8, ncol=4, frameon=False)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def plot_speed(path, limit_doc: dict, sweeps: dict, grid_step: float = 0.5, title: str | None = None):
    """Per layout: the physical limit (physical_limit.json) against each closed-loop per-layout v_ref^max
    (``sweeps``: label -> a row's list of vref_max_layouts.json); a layout below a grid is drawn at its
    start minus one step. ``title``: e.g. the machine and date of the measurement."""
    layouts = [r["trial"] for r in limit_doc["layouts"]]
    lo = limit_doc["grid"][0] - grid_step
    fig, ax = plt.subplots(figsize=(max(6.0, 0.35 * len(layouts) + 2.0) + 3.0, 3.6))
    lim = [lo if r["limit"] is None else r["limit"] for r in limit_doc["layouts"]]
    ax.bar(layouts, np.array(lim) - lo, bottom=lo, color="0.85", edgecolor="0.6", label="physical limit (escape exists)")
    marks = ("o", "s", "^", "D", "v")
    for (label, rows), m in zip(sweeps.items(), marks):
        by = {r["trial"]: (lo if r["vref_max"] is None else r["vref_max"]) for r in rows}
        ax.plot([t for t in layouts if t in by], [by[t] for t in layouts if t in by], m, ls="none", label=label)
    ax.set_xlabel(f"layout (seed {limit_doc['seed']})")
    ax.set_ylabel("v_ref [m/s]")
    ax.set_xticks(layouts)
    ax.set_ylim(lo, limit_doc["grid"][-1] + grid_step)
    ax.legend(loc="upper left", bbox_to_anchor=(1.01, 1.0), fontsize=8)
    if title:
        ax.set_title(title, fontsize=9)
    fig.tight_layout()
    fig.savefig(path, dpi=120)
    plt.close(fig)
