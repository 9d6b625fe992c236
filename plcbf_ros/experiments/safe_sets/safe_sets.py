"""Fig. 1 of the paper (Sec. VI-A): the safe sets each filter recovers on the double integrator's
velocity slice (vx, vy) = (2, 0), against the HJ viability kernel.

For every position of a grid on the slice (free of the disk) a robot starts at that position with the
slice velocity and runs the closed loop of each filter for ``steps`` control steps. The nominal
("cruise") holds the slice velocity, u_nom = clip(k_v (v_ref - v)), and so drives straight at the
disk from every start behind it: the filter alone keeps the robot out. Per start and filter:

  certified   the filter's certificate at t = 0: some H_T > 0 (PL-CBF: any library policy; the
              single-fallback methods: the trajectory they would apply, FilterInfo.H);
  collision   the true clearance ||p|| - R became negative;
  infeasible  no collision, but at some step the filter had no certificate (every H <= 0);
  safe        neither.

Rows: the single-fallback methods with the fallback ``stop`` and with ``up``; PL-CBF runs the whole
library (the same in both rows). R = obstacle radius + the filter's robot_radius (the kernel, the
filter and the collision test use the same disk). The kernel is plcbf_ros.experiments.safe_sets.hj_kernel's, on the
same a_max and R, interpolated on the slice. A certificate outside the kernel ("false certificate")
would be a bug or a boundary effect of the HJ grid: counted, and split by whether a kernel state lies
within one grid cell.
"""
from __future__ import annotations

import dataclasses
import json
import time
from pathlib import Path

import numpy as np

from .. import UsageError

ROWS = ("stop", "up")
COLUMNS = ("mps", "gatekeeper", "backup_cbf", "pcbf", "pl_cbf")
OUTCOMES = ("safe", "infeasible", "collision")


@dataclasses.dataclass(frozen=True)
class SliceGrid:
    """Start positions x_range x y_range every ``step`` m, with velocity ``velocity`` (the slice)."""

    x_range: tuple = (-10.0, 2.0)
    y_range: tuple = (-4.0, 4.0)
    step: float = 0.25
    velocity: tuple = (2.0, 0.0)

    def axes(self, step: float | None = None):
        s = self.step if step is None else step
        nx = int(round((self.x_range[1] - self.x_range[0]) / s)) + 1
        ny = int(round((self.y_range[1] - self.y_range[0]) / s)) + 1
        return np.linspace(*self.x_range, nx), np.linspace(*self.y_range, ny)

    def states(self, step: float | None = None):
        """(xs, ys, X (ny * nx, 4)) row-major over (y, x)."""
        xs, ys = self.axes(step)
        PX, PY = np.meshgrid(xs, ys)
        X = np.stack([PX.ravel(), PY.ravel(), np.full(PX.size, self.velocity[0]), np.full(PX.size, self.velocity[1])],
                     axis=1)
        return xs, ys, X


def parse_slice(text: str) -> tuple:
    """'vx=2,vy=0' -> (2.0, 0.0); raises UsageError naming the bad part."""
    vals = {}
    for part in filter(None, (p.strip() for p in text.split(","))):
        k, sep, v = part.partition("=")
        if not sep or k.strip() not in ("vx", "vy"):
            raise UsageError(f"--slice: '{part}' is not vx=<m/s> or vy=<m/s>")
        try:
            vals[k.strip()] = float(v)
        except ValueError:
            raise UsageError(f"--slice: '{part}': not a number") from None
    return vals.get("vx", 0.0), vals.get("vy", 0.0)


class DIWorld:
    """The true double integrator over one control period (exact ZOH, as DoubleIntegratorWorld.step)
    and the clearance to the disk of radius R at the origin, both vectorised over a batch."""

    def __init__(self, a_max: float, dt: float, radius: float):
        self.a_max, self.dt, self.radius = a_max, dt, radius

    def step(self, X, U):
        U = np.clip(U, -self.a_max, self.a_max)
        P, V = X[:, 0:2], X[:, 2:4]
        return np.concatenate([P + V * self.dt + 0.5 * U * self.dt ** 2, V + U * self.dt], axis=1)

    def clearance(self, X):
        return np.hypot(X[:, 0], X[:, 1]) - self.radius


def cruise_nominal(v_ref, a_max: float, k_v: float = 1.0):
    """u_nom = clip(k_v (v_ref - v), -a_max, a_max) for a batch (B, 4): hold the slice velocity."""
    v_ref = np.asarray(v_ref, float)
    return lambda X: np.clip(k_v * (v_ref[None, :] - X[:, 2:4]), -a_max, a_max)


def filter_for(params_file, method: str, fallback: str, overrides: dict | None = None):
    from ...config import load_filter

    ov = dict(overrides or {})
    ov["method"] = method
    if method != "pl_cbf":
        ov["backup_policy"] = fallback
        ov["verify_step"] = None
    if method == "gatekeeper":
        ov["nominal_policy"] = "nominal"
    return load_filter(params_file, overrides=ov)


def obstacle_snapshot(filt, obstacle_radius: float):
    from ...core.snapshot import make_snapshot

    return make_snapshot(np.array([[0.0, 0, 0, 0, 0, 0, obstacle_radius]]), 1.0, filt.spec.max_obstacles)


def runs(rows=ROWS, columns=COLUMNS) -> list:
    """(method, fallback) of every closed-loop run: PL-CBF once (its library is the same in both rows)."""
    out = [(c, r) for r in rows for c in columns if c != "pl_cbf"]
    if "pl_cbf" in columns:
        out.append(("pl_cbf", "library"))
    return out


def outcome(res) -> np.ndarray:
    """Per start: 0 safe, 1 infeasible, 2 collision (OUTCOMES)."""
    return np.where(res.collided, 2, np.where(res.lost, 1, 0))


def run_all(params_file, grid: SliceGrid, steps: int, obstacle_radius: float, overrides=None, rows=ROWS,
            columns=COLUMNS, log=print) -> dict:
    """Closed loops of every run from every free start of the grid: {(method, fallback): (BatchResult, seconds)}."""
    from ...methods.batch import run_batch

    xs, ys, X = grid.states()
    out = {}
    for method, fallback in runs(rows, columns):
        filt = filter_for(params_file, method, fallback, overrides)
        radius = obstacle_radius + float(np.asarray(filt.params.constraints.robot_radius))
        world = DIWorld(float(filt.spec.model.u_max[0]), filt.spec.dt, radius)
        free = world.clearance(X) >= 0
        t0 = time.perf_counter()
        res = run_batch(filt, obstacle_snapshot(filt, obstacle_radius), X[free],
                        cruise_nominal(grid.velocity, world.a_max), world.step, world.clearance, steps)
        sec = time.perf_counter() - t0
        log(f"  {method}:{fallback}: {int(free.sum())} starts x {steps} steps in {sec:.1f} s")
        out[(method, fallback)] = (res, sec, free)
    return out


def _near_kernel(mask_grid: np.ndarray, kernel_grid: np.ndarray) -> np.ndarray:
    """Cells of mask_grid with a kernel cell among their 8 neighbours (one grid cell away)."""
    k = np.pad(kernel_grid, 1)
    near = np.zeros_like(kernel_grid)
    for dy in (-1, 0, 1):
        for dx in (-1, 0, 1):
            near |= k[1 + dy: k.shape[0] - 1 + dy, 1 + dx: k.shape[1] - 1 + dx]
    return mask_grid & near


def summarize(results: dict, kernel: np.ndarray, shape) -> dict:
    """Per run: shares of the kernel (in %) certified at t = 0 and kept safe in the closed loop, false
    certificates and their split; kernel (ny * nx,) bool over the whole grid."""
    table = {}
    for (method, fallback), (res, sec, free) in results.items():
        K = kernel[free]
        n_k = max(int(K.sum()), 1)
        oc = outcome(res)
        cert = res.certified0
        false = cert & ~K
        grid_false = np.zeros(free.shape, bool)
        grid_false[free] = false
        beyond = grid_false & ~_near_kernel(grid_false.reshape(shape), kernel.reshape(shape)).ravel()
        table[f"{method}:{fallback}"] = {
            "method": method, "fallback": fallback,
            "certified_share_of_kernel_pct": 100.0 * float(np.sum(cert & K)) / n_k,
            "safe_share_of_kernel_pct": 100.0 * float(np.sum((oc == 0) & K)) / n_k,
            "collision_free_share_of_kernel_pct": 100.0 * float(np.sum((oc != 2) & K)) / n_k,
            "false_certificates": int(false.sum()),
            "false_certificates_beyond_one_cell": int(beyond.sum()),
            "certified_then_collided": int(np.sum(cert & (oc == 2))),
            "safe_outside_kernel": int(np.sum((oc == 0) & ~K)),
            "outcomes": {name: int(np.sum(oc == i)) for i, name in enumerate(OUTCOMES)},
            "starts": int(free.sum()), "kernel_starts": int(K.sum()), "seconds": round(sec, 1),
        }
    return table


DISPLAY = {"mps": "MPS", "gatekeeper": "gatekeeper", "backup_cbf": "Backup CBF", "pcbf": "PCBF", "pl_cbf": "PL-CBF"}


def markdown(table: dict, meta: dict) -> str:
    lines = [
        "# Fig. 1: safe sets on the double-integrator slice (vx, vy) = "
        f"({meta['velocity'][0]:g}, {meta['velocity'][1]:g}) m/s", "",
        f"Starts: positions x in [{meta['x_range'][0]:g}, {meta['x_range'][1]:g}] m, y in [{meta['y_range'][0]:g}, "
        f"{meta['y_range'][1]:g}] m every {meta['step']:g} m outside the disk ({meta['starts']} starts); disk radius "
        f"R = {meta['radius']:g} m (obstacle {meta['obstacle_radius']:g} + robot {meta['robot_radius']:g}); "
        f"a_max {meta['a_max']:g} m/s^2; filter horizon {meta['horizon']:g} s, dt {meta['dt']:g} s; closed loop "
        f"{meta['steps']} steps ({meta['steps'] * meta['dt']:g} s) with the cruise nominal (holds v = "
        f"({meta['velocity'][0]:g}, {meta['velocity'][1]:g})).",
        f"Reference: HJ viability kernel ({meta['kernel']['grid']}, horizon {meta['kernel']['horizon']:g} s): "
        f"{meta['kernel_fraction_pct']:.1f} % of the free starts ({meta['kernel_starts']}).", "",
        "| Method | Fallback | certified (% of kernel) | closed loop safe (% of kernel) | collision-free (% of kernel) "
        "| false certificates (beyond 1 cell) | certified then collided | safe / infeasible / collision | time [s] |",
        "|---|---|---|---|---|---|---|---|---|",
    ]
    for key, r in table.items():
        o = r["outcomes"]
        lines.append(f"| {DISPLAY.get(r['method'], r['method'])} | {r['fallback']} | "
                     f"{r['certified_share_of_kernel_pct']:.1f} | {r['safe_share_of_kernel_pct']:.1f} | "
                     f"{r['collision_free_share_of_kernel_pct']:.1f} | {r['false_certificates']} "
                     f"({r['false_certificates_beyond_one_cell']}) | {r['certified_then_collided']} | "
                     f"{o['safe']} / {o['infeasible']} / {o['collision']} | {r['seconds']:g} |")
    lines += ["", "certified: some H_T > 0 at t = 0. closed loop safe: no collision and a certificate at every step. "
              "infeasible: no collision, but some step without a certificate (every H <= 0; the filter then applies "
              "its fallback rule). A false certificate is a start certified outside the kernel; 'beyond 1 cell' "
              "counts those with no kernel start among their 8 grid neighbours."]
    return "\n".join(lines) + "\n"


COLORS = {"safe": "tab:green", "infeasible": "gold", "collision": "tab:red"}


def plot_fig1(path, grid: SliceGrid, results: dict, kernel_slice, radius: float, rows=ROWS, columns=COLUMNS,
              traj_step: float = 1.0):
    """Rows = fallbacks, columns = methods: certified starts shaded, closed-loop trajectories from the
    ``traj_step`` grid coloured by outcome, the kernel boundary dashed, the disk grey."""
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    xs, ys, X = grid.states()
    fxs, fys, FV = kernel_slice
    fig, axes = plt.subplots(len(rows), len(columns), figsize=(3.3 * len(columns), 3.0 * len(rows) + 1.0),
                             sharex=True, sharey=True, squeeze=False)
    every = max(int(round(traj_step / grid.step)), 1)
    ix = np.round((X[:, 0] - grid.x_range[0]) / grid.step).astype(int)
    iy = np.round((X[:, 1] - grid.y_range[0]) / grid.step).astype(int)
    coarse = (ix % every == 0) & (iy % every == 0)
    for r, row in enumerate(rows):
        for c, method in enumerate(columns):
            ax = axes[r, c]
            key = (method, "library" if method == "pl_cbf" else row)
            ax.contour(fxs, fys, FV, levels=[0.0], colors="k", linestyles="--", linewidths=1.2)
            ax.add_patch(plt.Circle((0, 0), radius, color="0.55", zorder=2))
            if key in results:
                res, _, free = results[key]
                cert = np.zeros(len(X), bool)
                cert[free] = res.certified0
                ax.pcolormesh(xs, ys, cert.reshape(len(ys), len(xs)).astype(float), cmap="Greens", vmin=0, vmax=3.5,
                              shading="nearest", zorder=0)
                oc = outcome(res)
                sel = coarse[free]
                for j in np.flatnonzero(sel):
                    col = COLORS[OUTCOMES[oc[j]]]
                    ax.plot(res.states[j, :, 0], res.states[j, :, 1], color=col, lw=0.7, zorder=3)
                    ax.plot(res.states[j, 0, 0], res.states[j, 0, 1], "o", color=col, ms=2.2, zorder=4)
            ax.set_xlim(grid.x_range[0] - 0.5, grid.x_range[1] + 4.0)
            ax.set_ylim(grid.y_range[0] - 2.0, grid.y_range[1] + 2.0)
            ax.set_aspect("equal")
            if r == 0 or method != "pl_cbf":
                ax.set_title(DISPLAY[method] + (" (library)" if method == "pl_cbf" else f" ({row})"), fontsize=10)
            else:
                ax.set_title("PL-CBF (library, as above)", fontsize=10)
            if c == 0:
                ax.set_ylabel(f"fallback {row}\ny [m]")
            if r == len(rows) - 1:
                ax.set_xlabel("x [m]")
    handles = [Line2D([], [], color=COLORS[o], lw=1.5, label=f"closed loop {o}") for o in OUTCOMES]
    handles += [Patch(color=plt.get_cmap("Greens")(1 / 3.5), label="certified at t = 0 (H_T > 0)"),
                Line2D([], [], color="k", ls="--", label="HJ viability kernel boundary"),
                Patch(color="0.55", label=f"disk (obstacle + robot radius, {radius:g} m)")]
    fig.legend(handles=handles, loc="lower center", ncol=6, fontsize=8, frameon=False)
    fig.suptitle(f"Safe sets on the slice (vx, vy) = ({grid.velocity[0]:g}, {grid.velocity[1]:g}) m/s", fontsize=11)
    fig.tight_layout(rect=(0, 0.05, 1, 0.96))
    fig.savefig(path, dpi=110)
    plt.close(fig)


FINE = 5      # the kernel boundary is drawn from a slice FINE times finer than the start grid


def kernel_slice(spec, grid: SliceGrid, out_dir: Path, cache_dir="out/hj_kernel", log=print):
    """(xs, ys, V) of the HJ kernel on the slice at grid.step / FINE (the start grid's nodes included) and
    the kernel's metadata. Read from ``kernel_slice_<key>.npz`` in out_dir or docs/results/ when one matches the
    kernel spec and the slice; otherwise interpolated from the 4-D kernel (hj_kernel.load_or_compute:
    computed once, cached in cache_dir) and saved to out_dir."""
    from . import hj_kernel

    tag = f"{spec.key()}|{grid.x_range}|{grid.y_range}|{grid.step}|{grid.velocity}"
    name = f"kernel_slice_{spec.key()}.npz"
    for folder in (Path(out_dir), Path("docs") / "results"):
        f = folder / name
        if f.exists():
            try:
                with np.load(f, allow_pickle=False) as z:
                    if str(z["tag"]) == tag:
                        meta = json.loads(str(z["meta"]))
                        log(f"kernel slice: {f}")
                        return (z["xs"], z["ys"], z["V"]), meta
            except (OSError, KeyError, ValueError):
                log(f"kernel slice: {f} unreadable, recomputing")
    kernel = hj_kernel.load_or_compute(spec, cache_dir=cache_dir, log=log)
    xs, ys = grid.axes(grid.step / FINE)
    PX, PY = np.meshgrid(xs, ys)
    S = np.stack([PX, PY, np.full(PX.shape, grid.velocity[0]), np.full(PX.shape, grid.velocity[1])], axis=-1)
    V = kernel.value_at(S)
    if np.isnan(V).any():
        raise UsageError("kernel: the slice leaves the HJ grid (widen hj_kernel.KernelSpec lower/upper)")
    meta = {"grid": "x".join(str(p) for p in spec.points) + " over " +
                    " x ".join(f"[{a:g}, {b:g}]" for a, b in zip(spec.lower, spec.upper)),
            "horizon": spec.horizon, "run_time_s": round(float(kernel.run_time_s), 1), "key": spec.key(),
            "convergence": {k: v for k, v in kernel.convergence.items() if not isinstance(v, list)}}
    Path(out_dir).mkdir(parents=True, exist_ok=True)
    np.savez_compressed(Path(out_dir) / name, xs=xs, ys=ys, V=V.astype(np.float32), tag=tag, meta=json.dumps(meta))
    return (xs, ys, V), meta


def main_safe_sets(args) -> int:
    from ...config import ConfigError
    from . import hj_kernel

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    grid = SliceGrid(tuple(args.x_range), tuple(args.y_range), args.step, parse_slice(args.slice))
    overrides = {}
    if args.robot_radius is not None:
        overrides["robot_radius"] = args.robot_radius
    if args.horizon is not None:
        overrides["horizon"] = args.horizon
    columns = tuple(args.methods)
    bad = [c for c in columns if c not in COLUMNS]
    if bad:
        raise UsageError(f"--methods: unknown {bad} (known: {list(COLUMNS)})")
    try:
        probe = filter_for(args.params, "pl_cbf", "library", overrides)
    except (ConfigError, OSError) as exc:
        raise UsageError(f"--params: {exc}") from None
    if probe.spec.model.name != "double_integrator":
        raise UsageError(f"--params: safe-sets needs the double integrator (got model '{probe.spec.model.name}')")
    robot_radius = float(np.asarray(probe.params.constraints.robot_radius))
    radius = args.obstacle_radius + robot_radius
    a_max = float(probe.spec.model.u_max[0])
    xs, ys, X = grid.states()
    n_free = int(np.sum(np.hypot(X[:, 0], X[:, 1]) >= radius))
    plan = runs(ROWS, columns)
    print(f"safe-sets: {len(plan)} closed-loop runs ({', '.join(f'{m}:{f}' for m, f in plan)}) x {n_free} starts "
          f"x {args.steps} steps; HJ kernel {args.hj_points}^4, R = {radius:g} m", flush=True)
    spec = hj_kernel.KernelSpec(a_max=a_max, radius=radius, points=(args.hj_points,) * 4)
    (fxs, fys, FV), kmeta = kernel_slice(spec, grid, out, cache_dir=args.kernel_cache)
    kernel = (FV[::FINE, ::FINE] > 0).ravel()
    results = run_all(args.params, grid, args.steps, args.obstacle_radius, overrides, ROWS, columns)
    table = summarize(results, kernel, (len(ys), len(xs)))
    free = np.hypot(X[:, 0], X[:, 1]) >= radius
    meta = {"velocity": list(grid.velocity), "x_range": list(grid.x_range), "y_range": list(grid.y_range),
            "step": grid.step, "starts": n_free, "radius": radius, "obstacle_radius": args.obstacle_radius,
            "robot_radius": robot_radius, "a_max": a_max, "horizon": probe.spec.horizon_steps * probe.spec.dt,
            "dt": probe.spec.dt, "steps": args.steps, "params": str(args.params), "kernel": kmeta,
            "kernel_starts": int(np.sum(kernel & free)),
            "kernel_fraction_pct": 100.0 * float(np.sum(kernel & free)) / max(n_free, 1)}
    (out / "fig1.md").write_text(markdown(table, meta))
    (out / "fig1.json").write_text(json.dumps({"meta": meta, "rows": table}, indent=1))
    plot_fig1(out / "fig1.png", grid, results, (fxs, fys, FV), radius, ROWS, columns, args.traj_step)
    print((out / "fig1.md").read_text())
    print(f"wrote {out / 'fig1.md'}, {out / 'fig1.json'}, {out / 'fig1.png'}")
    return 0
