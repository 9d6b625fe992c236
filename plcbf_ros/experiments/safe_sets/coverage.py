"""`plcbf-eval coverage`: how much of the viability kernel a policy library certifies (paper Thm. 1).

The PL-CBF certificate at a state is "some library policy has H_T > 0" (eq. 9); Thm. 1 bounds the gap
between the union of the policies' certified sets and the viability kernel by how densely the library
covers the maneuvers the kernel needs. For a model whose kernel can be computed (the double
integrator: hj_kernel.py), this tool measures the gap on a velocity slice: the certified share of the
kernel, per policy and for the library, the starts certified outside the kernel (must not exist up
to the HJ grid's resolution) and the kernel states that NO policy certifies, i.e. where a maneuver is
missing. Several libraries can be compared in one run (``--libraries``); each gets a panel of
coverage.png with the kernel boundary dashed, every certified start coloured by the policy with the
largest H_T, and the uncovered kernel states marked.
"""
from __future__ import annotations

import json
from pathlib import Path

import numpy as np

from .. import UsageError
from .safe_sets import FINE, SliceGrid, _near_kernel, kernel_slice, obstacle_snapshot, parse_slice

# models with a computable reference kernel
REFERENCES = ("double_integrator",)


def certificates(filt, grid: SliceGrid, obstacle_radius: float):
    """H_T (B, P) of every policy at every start of the grid (one batched filter step, eq. 9)."""
    from ...methods.batch import batched_step

    _, _, X = grid.states()
    init, step = batched_step(filt, obstacle_snapshot(filt, obstacle_radius))
    U = np.zeros((len(X), filt.spec.model.m))
    _, H, _, _ = step(init(len(X)), X, U)
    return np.asarray(H)


def coverage(filt, grid: SliceGrid, kernel: np.ndarray, radius: float, obstacle_radius: float) -> dict:
    """Shares of the kernel (%) certified per policy and by the library; uncovered kernel states."""
    xs, ys, X = grid.states()
    H = certificates(filt, grid, obstacle_radius)
    free = np.hypot(X[:, 0], X[:, 1]) >= radius
    K = kernel & free
    n_k = max(int(K.sum()), 1)
    cert = np.any(H > 0, axis=1) & free
    false = cert & ~kernel
    beyond = false & ~_near_kernel(false.reshape(len(ys), len(xs)), kernel.reshape(len(ys), len(xs))).ravel()
    uncovered = K & ~cert
    return {
        "policies": list(filt.policy_names),
        "library_share_of_kernel_pct": 100.0 * float(np.sum(cert & K)) / n_k,
        "policy_share_of_kernel_pct": {name: 100.0 * float(np.sum((H[:, i] > 0) & K)) / n_k
                                       for i, name in enumerate(filt.policy_names)},
        "kernel_starts": int(K.sum()), "free_starts": int(free.sum()),
        "false_certificates": int(false.sum()), "false_certificates_beyond_one_cell": int(beyond.sum()),
        "uncovered": [[float(X[j, 0]), float(X[j, 1])] for j in np.flatnonzero(uncovered)],
        "_H": H, "_free": free,
    }


def markdown(results: dict, meta: dict) -> str:
    lines = [f"# Library coverage of the HJ viability kernel on the slice (vx, vy) = ({meta['velocity'][0]:g}, "
             f"{meta['velocity'][1]:g}) m/s", "",
             f"Starts x in [{meta['x_range'][0]:g}, {meta['x_range'][1]:g}] m, y in [{meta['y_range'][0]:g}, "
             f"{meta['y_range'][1]:g}] m every {meta['step']:g} m; disk R = {meta['radius']:g} m; a_max "
             f"{meta['a_max']:g} m/s^2; horizon {meta['horizon']:g} s. Kernel: HJ {meta['kernel']['grid']}, "
             f"{meta['kernel_fraction_pct']:.1f} % of the free starts.", "",
             "| Library | policies | certified (% of kernel) | uncovered kernel starts | false certificates "
             "(beyond 1 cell) | per policy (% of kernel) |", "|---|---|---|---|---|---|"]
    for name, r in results.items():
        per = ", ".join(f"{p} {v:.1f}" for p, v in r["policy_share_of_kernel_pct"].items())
        lines.append(f"| {name} | {len(r['policies'])} | {r['library_share_of_kernel_pct']:.1f} | "
                     f"{len(r['uncovered'])} of {r['kernel_starts']} | {r['false_certificates']} "
                     f"({r['false_certificates_beyond_one_cell']}) | {per} |")
    for name, r in results.items():
        if r["uncovered"]:
            pts = np.asarray(r["uncovered"])
            lines += ["", f"{name}: {len(pts)} kernel starts no policy certifies, x in [{pts[:, 0].min():g}, "
                      f"{pts[:, 0].max():g}] m, |y| in [{np.abs(pts[:, 1]).min():g}, {np.abs(pts[:, 1]).max():g}] m "
                      "(coverage.json lists them): a maneuver that reaches these states' safe behaviour is missing."]
    return "\n".join(lines) + "\n"


def plot(path, grid: SliceGrid, results: dict, kernel_slice_values, radius: float):
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt
    from matplotlib.lines import Line2D
    from matplotlib.patches import Patch

    xs, ys, X = grid.states()
    fxs, fys, FV = kernel_slice_values
    fig, axes = plt.subplots(1, len(results), figsize=(5.6 * len(results), 5.0), squeeze=False, sharey=True)
    cmap = plt.get_cmap("tab10")
    names = list(dict.fromkeys(p for r in results.values() for p in r["policies"]))
    color = {p: cmap(i % 10) for i, p in enumerate(names)}
    for ax, (name, r) in zip(axes[0], results.items()):
        H, free = r["_H"], r["_free"]
        best = np.argmax(H, axis=1)
        cert = np.any(H > 0, axis=1) & free
        for i, pol in enumerate(r["policies"]):
            m = cert & (best == i)
            ax.scatter(X[m, 0], X[m, 1], s=7, color=color[pol], marker="s", linewidths=0)
        if r["uncovered"]:
            u = np.asarray(r["uncovered"])
            ax.scatter(u[:, 0], u[:, 1], s=22, color="red", marker="x")
        ax.contour(fxs, fys, FV, levels=[0.0], colors="k", linestyles="--", linewidths=1.2)
        ax.add_patch(plt.Circle((0, 0), radius, color="0.55"))
        ax.set_aspect("equal")
        ax.set_title(f"{name}: {r['library_share_of_kernel_pct']:.1f} % of the kernel certified\n"
                     f"({len(r['uncovered'])} kernel starts uncovered)", fontsize=10)
        ax.set_xlabel("x [m]")
    axes[0, 0].set_ylabel("y [m]")
    handles = [Line2D([], [], ls="", marker="s", color=color[p], label=f"certified; largest H_T: {p}") for p in names]
    handles += [Line2D([], [], ls="", marker="x", color="red", label="in the kernel, no policy certifies"),
                Line2D([], [], color="k", ls="--", label="HJ viability kernel boundary"),
                Patch(color="0.55", label=f"disk R = {radius:g} m")]
    fig.legend(handles=handles, loc="lower center", ncol=min(len(handles), 5), fontsize=8, frameon=False)
    fig.tight_layout(rect=(0, 0.12, 1, 1))
    fig.savefig(path, dpi=110)
    plt.close(fig)


def main_coverage(args) -> int:
    from ...config import ConfigError, load_filter
    from . import hj_kernel

    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    grid = SliceGrid(tuple(args.x_range), tuple(args.y_range), args.step, parse_slice(args.slice))
    libraries = args.libraries or [None]
    filters = {}
    for lib in libraries:
        ov = {"method": "pl_cbf"}
        if args.robot_radius is not None:
            ov["robot_radius"] = args.robot_radius
        if lib is not None:
            if not Path(lib).is_file():
                raise UsageError(f"--libraries: file not found: {lib}")
            ov["library_file"] = str(Path(lib).resolve())
        try:
            filt = load_filter(args.params, overrides=ov)
        except (ConfigError, OSError) as exc:
            raise UsageError(f"--params: {exc}") from None
        if filt.spec.model.name not in REFERENCES:
            raise UsageError(f"coverage: no reference kernel for model '{filt.spec.model.name}' "
                             f"(computable for: {list(REFERENCES)})")
        filters[Path(lib).stem if lib else Path(args.params).stem] = filt
    first = next(iter(filters.values()))
    radius = args.obstacle_radius + float(np.asarray(first.params.constraints.robot_radius))
    a_max = float(first.spec.model.u_max[0])
    print(f"coverage: {len(filters)} libraries ({', '.join(filters)}) on the slice vx,vy = {grid.velocity}, "
          f"R = {radius:g} m, HJ kernel {args.hj_points}^4", flush=True)
    spec = hj_kernel.KernelSpec(a_max=a_max, radius=radius, points=(args.hj_points,) * 4)
    (fxs, fys, FV), kmeta = kernel_slice(spec, grid, out, cache_dir=args.kernel_cache)
    kernel = (FV[::FINE, ::FINE] > 0).ravel()
    results = {name: coverage(f, grid, kernel, radius, args.obstacle_radius) for name, f in filters.items()}
    _, _, X = grid.states()
    free = np.hypot(X[:, 0], X[:, 1]) >= radius
    meta = {"velocity": list(grid.velocity), "x_range": list(grid.x_range), "y_range": list(grid.y_range),
            "step": grid.step, "radius": radius, "a_max": a_max, "horizon": first.spec.horizon_steps * first.spec.dt,
            "kernel": kmeta, "kernel_fraction_pct": 100.0 * float(np.sum(kernel & free)) / max(int(free.sum()), 1)}
    (out / "coverage.md").write_text(markdown(results, meta))
    public = {k: {kk: vv for kk, vv in v.items() if not kk.startswith("_")} for k, v in results.items()}
    (out / "coverage.json").write_text(json.dumps({"meta": meta, "libraries": public}, indent=1))
    plot(out / "coverage.png", grid, results, (fxs, fys, FV), radius)
    print((out / "coverage.md").read_text())
    print(f"wrote {out / 'coverage.md'}, {out / 'coverage.json'}, {out / 'coverage.png'}")
    return 0
