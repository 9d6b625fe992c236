"""PNG plot of a plcbf-launch run (run.png), time in simulated seconds on every time axis.

Panels: the trajectory with the obstacles; ``selected_policy`` per command with ``intervening`` (the words
of /diagnostics; the commands the filter changed in red, over shaded bands; more than 16 policies are
grouped by family, ``heading_12`` under ``heading``); each input's intervention (u - u_nom) divided by
its input box half-width; H_T of the selected policy beside the true clearance, their zeros at one
height, the clearance axis clipped at CLEARANCE_AXIS_M with its minimum marked, fallback commands
(status other than ok) marked per reason; the speed. Where the filter changed commands, a bottom row zooms the selected_policy, intervention and
certificate panels on that window (first to last change, with a margin; shaded in the panels above)
and the title says how many commands it changed; otherwise the title says it never intervened.
"""
from __future__ import annotations

import re

import matplotlib

matplotlib.use("Agg")
import matplotlib.pyplot as plt  # noqa: E402
import numpy as np  # noqa: E402

STALE_NOMINAL = "13"    # published by the status timer, not in answer to a nominal command
CLEARANCE_AXIS_M = 5.0  # the clearance axis stops here (a 0.3 m clearance is invisible on a 0-70 m axis)
MAX_POLICY_LABELS = 16  # more policies than this: one y row per family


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
            "H": H, "scaled": scaled, "half_width": half, "status": [str(d.get("status_code", "0")) for d in cmds]}


def policy_family(name: str) -> str:
    """``heading_12`` -> ``heading``, ``fast_3`` -> ``fast``; a name without a trailing number is its own."""
    return re.sub(r"[_-]?\d+$", "", name) or name


def policy_rows(selected: list) -> tuple:
    """(y per command, tick positions, tick labels): one row per policy name, or, with more than
    MAX_POLICY_LABELS names, one row per family (``policy_family``) with its members spread across
    [-0.35, 0.35] around it in name order and labelled ``family (members)``."""
    names = sorted(set(selected))
    if len(names) <= MAX_POLICY_LABELS:
        return np.array([names.index(s) for s in selected], float), list(range(len(names))), names
    families = sorted({policy_family(n) for n in names})
    members = {f: sorted((n for n in names if policy_family(n) == f), key=_natural) for f in families}
    offset = {n: (0.0 if len(ms) == 1 else -0.35 + 0.7 * i / (len(ms) - 1))
              for ms in members.values() for i, n in enumerate(ms)}
    y = np.array([families.index(policy_family(s)) + offset[s] for s in selected], float)
    return y, list(range(len(families))), [f"{f} ({len(members[f])})" for f in families]


def _natural(name: str):
    m = re.search(r"(\d+)$", name)
    return (name[: m.start()] if m else name, int(m.group(1)) if m else -1)


def align_zeros(left, right) -> None:
    """y-limits of two twin axes widened (never narrowed) so that y = 0 sits at the same height on both,
    each range containing 0."""
    lims = []
    for ax in (left, right):
        lo, hi = ax.get_ylim()
        lo, hi = min(lo, 0.0), max(hi, 0.0)
        span = hi - lo if hi > lo else 1.0
        lims.append([lo if lo < 0 else -0.05 * span, hi if hi > 0 else 0.05 * span])
    f = max(-lo / (hi - lo) for lo, hi in lims)          # zero's height as a fraction of the axis
    for ax, (lo, hi) in zip((left, right), lims):
        if -lo / (hi - lo) < f:
            lo = -f * hi / (1.0 - f)
        else:
            hi = -lo * (1.0 - f) / f
        ax.set_ylim(lo, hi)


def _speed(world, traj):
    names = list(getattr(world, "state_names", []))
    if len(traj) == 0 or not names:
        return None
    if "V" in names:
        return traj[:, names.index("V")]
    idx = [names.index(n) for n in ("vx", "vy", "vz") if n in names]
    return np.linalg.norm(traj[:, idx], axis=1) if idx else None


def intervention_window(t: np.ndarray, intervening: np.ndarray, t_end: float, min_margin: float = 1.0,
                        margin_fraction: float = 0.15):
    """(lo, hi): the span from the first to the last command the filter changed, widened on each side by
    max(min_margin, margin_fraction x its length) and clipped to [0, t_end]; None if it changed none."""
    if not np.any(intervening):
        return None
    first, last = float(np.min(t[intervening])), float(np.max(t[intervening]))
    margin = max(min_margin, margin_fraction * (last - first))
    return max(0.0, first - margin), min(max(float(t_end), last), last + margin)


def intervening_runs(t: np.ndarray, intervening: np.ndarray, dt: float) -> list:
    """[(t0, t1)] of each run of consecutive changed commands, each command covering t +- dt/2."""
    runs, start = [], None
    for k, on in enumerate(list(intervening) + [False]):
        if on and start is None:
            start = k
        elif not on and start is not None:
            runs.append((float(t[start]) - dt / 2, float(t[k - 1]) + dt / 2))
            start = None
    return runs


def _title(series: dict, window) -> str:
    n, on = len(series["t"]), series["intervening"]
    if window is None:
        return f"the filter never intervened: none of the {n} commands was changed (no zoom row)"
    t_on = series["t"][on]
    return (f"the filter intervened on {int(on.sum())} of {n} commands, between t = {t_on.min():.2f} and "
            f"{t_on.max():.2f} s; bottom row: zoom on {window[0]:.2f} - {window[1]:.2f} s (shaded above)")


def plot_run(path, world, traj: np.ndarray, diags: list, selected: list = None, *, steps=None, clearance=None,
             input_box=None, note=None, stalls=(), misses=(), min_clearance=None) -> None:
    """``steps``: simulated steps of the run (the tracks of moving obstacles); default len(traj) - 1.
    ``clearance``: the simulator's true clearance per published state; ``min_clearance``: the simulator's own
    minimum over every step (its summary), marked at the last step when it is below every recorded state's
    (the states of the last steps before a collision may not reach the recorder); ``input_box``: (names, lower, upper);
    ``note``: a second title line (how a failed or interrupted run ended). ``stalls``: [{"t_s", "length_s"}]
    (report.deadline_summary), shaded in purple on the time panels; ``misses``: the times of late answers,
    ticks along the top of the selected_policy panel.
    Where the filter changed a command, a bottom row repeats the selected_policy, intervention and
    certificate panels over the intervention window (``intervention_window``)."""
    dt = float(world.dt)
    series = command_series(diags, input_box, dt)
    t_end = max(len(traj) - 1, 0) * dt
    window = intervention_window(series["t"], series["intervening"], max(t_end, float(np.max(series["t"], initial=0))))
    rows = 3 if window is None else 4
    fig = plt.figure(figsize=(14, 11 if window is None else 14.5))
    grid = fig.add_gridspec(rows, 6, height_ratios=[1.25, 1.0, 1.0, 1.0][:rows])
    _trajectory(fig.add_subplot(grid[0, :]), world, traj, steps)
    sel_ax = _selected_panel(fig.add_subplot(grid[1, :3]), series, dt)     # its red bands mark the changes
    timed = [sel_ax, _intervention_panel(fig.add_subplot(grid[1, 3:]), series, input_box, shade=window)]
    low = None if min_clearance is None else (float(steps if steps is not None else len(traj) - 1) * dt,
                                              float(min_clearance))
    cert = _certificate_panel(fig.add_subplot(grid[2, :3]), series, clearance, dt, shade=window, low=low)
    timed += list(cert) if isinstance(cert, (list, tuple)) else [cert]
    timed.append(_speed_panel(fig.add_subplot(grid[2, 3:]), world, traj, dt, shade=window))
    mark_timing(timed, sel_ax, stalls, misses)
    if window is not None:        # the same panels over the window, without legends (the same marks)
        _zoom([_selected_panel(fig.add_subplot(grid[3, :2]), series, dt, legend=False)], window,
              "zoom: selected_policy, changed commands in red", fit_y=False)
        _zoom([_intervention_panel(fig.add_subplot(grid[3, 2:4]), series, input_box, legend=False)], window,
              "zoom: intervention per input")
        cert_zoom = _certificate_panel(fig.add_subplot(grid[3, 4:]), series, clearance, dt, legend=False, low=low)
        _zoom(cert_zoom, window, "zoom: certificate and true clearance")
        if len(cert_zoom) == 2:
            lo, hi = cert_zoom[1].get_ylim()
            cert_zoom[1].set_ylim(lo, min(hi, CLEARANCE_AXIS_M))
            align_zeros(*cert_zoom)
    fig.suptitle(_title(series, window) + ("" if not note else f"\n{note}"), fontsize=11,
                 color="k" if not note else "tab:red")
    fig.tight_layout()
    fig.savefig(path, dpi=90)
    plt.close(fig)


def mark_timing(axes, miss_ax, stalls, misses) -> None:
    """Each stall as a purple band (labelled once) on every time panel in ``axes``; each deadline miss as a
    purple tick along the top of ``miss_ax``."""
    for ax in axes:
        if ax is None:
            continue
        for k, st in enumerate(stalls):
            if st.get("t_s") is not None:
                ax.axvspan(st["t_s"], st["t_s"] + st["length_s"], color="purple", alpha=0.25, lw=0,
                           label=f"stall ({len(stalls)}): no command" if k == 0 and ax is miss_ax else None)
    if miss_ax is not None and len(misses):
        miss_ax.plot(misses, np.full(len(misses), 1.0), "|", color="purple", ms=10, mew=1.2,
                     transform=miss_ax.get_xaxis_transform(), label=f"late answer ({len(misses)})")
    if miss_ax is not None and (stalls or len(misses)):
        miss_ax.legend(fontsize=7, loc="lower right")


def _shade(ax, window) -> None:
    if window is not None:
        ax.axvspan(*window, color="gold", alpha=0.15, lw=0, label="zoomed in the bottom row")


def _selected_panel(ax, series: dict, dt: float, legend: bool = True, shade=None):
    """selected_policy per command; the commands the filter changed in red, over red bands."""
    t_cmd, names = series["t"], sorted(set(series["selected"]))
    _shade(ax, shade)
    if names:
        idx, ticks, labels = policy_rows(series["selected"])
        on = series["intervening"]
        for k, (t0, t1) in enumerate(intervening_runs(t_cmd, on, dt)):
            ax.axvspan(t0, t1, color="tab:red", alpha=0.12, lw=0,
                       label="steps where the filter changed the command" if k == 0 else None)
        ax.plot(t_cmd[~on], idx[~on], ".", color="0.5", ms=3, label="intervening False (nominal passed unchanged)")
        ax.plot(t_cmd[on], idx[on], ".", color="tab:red", ms=4, label="intervening True (command changed)")
        ax.set_yticks(ticks, labels, fontsize=8 if len(names) > MAX_POLICY_LABELS else None)
        ax.set_ylim(-0.5, len(ticks) - 0.5)
        if legend:
            ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_title("selected_policy (the QP's backup; on a fallback: the policy applied)", fontsize=10)
    return ax


def _intervention_panel(ax, series: dict, input_box, legend: bool = True, shade=None):
    """(u - u_nom) per input divided by its box half-width (model units without a box)."""
    _shade(ax, shade)
    labels = list(input_box[0]) if input_box is not None else [f"u{i}" for i in range(series["scaled"].shape[1])]
    for i, name in enumerate(labels[:series["scaled"].shape[1]]):
        ax.plot(series["t"], series["scaled"][:, i], lw=1, label=f"{name} (half-width {series['half_width'][i]:.3g})")
    ax.axhline(0.0, color="k", lw=0.5, label="0: nominal unchanged")
    ax.set_xlabel("time [s]")
    ax.set_ylabel("(u - u_nom) / box half-width" if input_box is not None else "u - u_nom (model units)")
    ax.set_title("intervention per input")
    if legend and labels:
        ax.legend(loc="best", fontsize=8)
    return ax


def _certificate_panel(ax, series: dict, clearance, dt: float, legend: bool = True, shade=None, low=None) -> list:
    """H_T of the selected policy (left axis) beside the simulator's true clearance (right axis); ``low``:
    (t, the simulator's minimum clearance) of the whole run. Returns the axes drawn on (the right one only
    with a clearance)."""
    _shade(ax, shade)
    ax.plot(series["t"], series["H"], "g-", lw=1, label="H_T of selected_policy (left axis)")
    ax.axhline(0.0, color="0.3", lw=0.8, ls=":", label="0: H_T = 0 and collision, on both axes")
    _mark_fallbacks(ax, series)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("H_T (worst case over the horizon)", color="g")
    ax.set_title("certificate and true clearance")
    axes, handles = [ax], ax.get_legend_handles_labels()
    if clearance is not None and len(clearance):
        right = ax.twinx()        # clearance spans tens of metres, H_T about one: an axis each, zeros aligned
        c = np.asarray(clearance, float)
        tc = np.arange(len(c)) * dt
        right.plot(tc, c, "b-", lw=1, label="true clearance (right axis)")
        if np.isfinite(c).any():
            k = int(np.nanargmin(c))
            if low is not None and np.isfinite(low[1]) and low[1] < c[k] - 1e-9:
                right.plot([low[0]], [low[1]], "bv", ms=6, label=f"min clearance {low[1]:.2f} m at the end "
                           f"(t = {low[0]:.2f} s; simulator: after the last recorded state)")
            else:
                right.plot([tc[k]], [c[k]], "bv", ms=6, label=f"min clearance {c[k]:.2f} m at t = {tc[k]:.2f} s")
            top = float(np.nanmax(c))
            bottom = min(float(np.nanmin(c)), 0.0, low[1] if low is not None and np.isfinite(low[1]) else 0.0)
            if top > CLEARANCE_AXIS_M:
                right.set_ylim(bottom - 0.1, CLEARANCE_AXIS_M)
        clipped = f", clipped at {CLEARANCE_AXIS_M:g} m" if np.nanmax(c) > CLEARANCE_AXIS_M else ""
        right.set_ylabel(f"true clearance [m] (simulator{clipped})", color="b")
        align_zeros(ax, right)
        more = right.get_legend_handles_labels()
        handles = (handles[0] + more[0], handles[1] + more[1])
        axes.append(right)
    if legend:
        ax.legend(*handles, loc="best", fontsize=8)
    return axes


def _mark_fallbacks(ax, series: dict) -> None:
    """Each command whose status is not ok (a fallback, stale or bad input), at its H_T (at 0 where there
    is none), one marker style per status, labelled ``status <code>: <reason> (<count>)``."""
    from ..core.status import Status

    status = np.array(series["status"])
    for j, code in enumerate(sorted(set(status) - {"0"}, key=int)):
        at = status == code
        y = np.where(np.isfinite(series["H"][at]), series["H"][at], 0.0)
        try:
            reason = Status(int(code)).reason
        except ValueError:
            reason = "unknown"
        ax.plot(series["t"][at], y, "xs+D"[j % 4], color="k", ms=5, ls="none",
                label=f"status {code}: {reason} ({int(at.sum())})")


def _speed_panel(ax, world, traj, dt: float, shade=None):
    _shade(ax, shade)
    speed = _speed(world, traj)
    if speed is not None:
        ax.plot(np.arange(len(speed)) * dt, speed, "k-", lw=1, label="speed")
    if ax.get_legend_handles_labels()[0]:
        ax.legend(loc="best", fontsize=8)
    ax.set_xlabel("time [s]")
    ax.set_ylabel("speed [m/s]")
    ax.set_title("speed")
    return ax


def _zoom(axes: list, window, title: str, fit_y: bool = True) -> None:
    """x-limits on ``window`` and ``title``; with ``fit_y`` the y-limits fitted to the data drawn inside
    the window and the horizontal reference lines (axhline), axis by axis."""
    axes[0].set_title(title, fontsize=10)
    for ax in axes:
        ax.set_xlim(*window)
        if not fit_y:
            continue
        ys = []
        for line in ax.get_lines():
            x, y = np.asarray(line.get_xdata(), float), np.asarray(line.get_ydata(), float)
            if line.get_transform() is not ax.transData:          # axhline: a reference level
                ys.append(y[:1])
            else:
                ys.append(y[(x >= window[0]) & (x <= window[1])])
        ys = np.concatenate(ys) if ys else np.zeros(0)
        ys = ys[np.isfinite(ys)]
        if len(ys):
            lo, hi = float(ys.min()), float(ys.max())
            pad = 0.06 * (hi - lo) if hi > lo else max(abs(hi), 1.0) * 0.1
            ax.set_ylim(lo - pad, hi + pad)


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
