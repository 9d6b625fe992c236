"""Collisions and progress against perception quality: the rows of an evaluation at several levels of a
perception file (experiments/perception_spec.py), written as perception.md, perception.json and
perception.png (failures and progress against the level, one line per row).

Progress is the row's own measure relative to the same row with exact perception (level 0) when the sweep
has that level: the distance driven (highway: final x) or the route flown (quadrotor: progress_m).
"""
from __future__ import annotations

import json
from pathlib import Path


def sweep_rows(levels: dict, progress_key: str) -> list:
    """Flat rows {level, method, fallback, trials, failures, collisions, infeasible_steps, steps, progress,
    progress_rel} from {level: (summary rows, results)}; progress = the mean of ``progress_key`` of the
    results of the row, progress_rel = progress / the row's progress at level 0 (None without level 0)."""
    import numpy as np

    out = []
    base = {}
    for level in sorted(levels):
        rows, results = levels[level]
        for r in rows:
            rs = [x for x in results if x.method == r["method"] and x.fallback == r["fallback"]]
            prog = float(np.mean([getattr(x, progress_key) for x in rs])) if rs else float("nan")
            key = (r["method"], r["fallback"])
            if level == 0:
                base[key] = prog
            out.append({"level": level, "method": r["method"], "fallback": r["fallback"], "trials": r["trials"],
                        "failures": r["failures"], "collisions": r["collisions"],
                        "infeasible_steps": r["infeasible_steps"], "steps": r["steps"], "progress": prog,
                        "progress_rel": (prog / base[key]) if base.get(key) else None})
    return out


def markdown(rows, title: str, unit: str) -> str:
    lines = [title, "", f"| level | row | failures | collisions | certificate lost (steps) | progress [{unit}] | "
             "progress / exact |", "|---|---|---|---|---|---|---|"]
    for r in rows:
        rel = "-" if r["progress_rel"] is None else f"{100 * r['progress_rel']:.1f} %"
        lines.append(f"| {r['level']:g} | {r['method']}:{r['fallback']} | {r['failures']}/{r['trials']} | "
                     f"{r['collisions']} | {r['infeasible_steps']}/{r['steps']} | {r['progress']:.1f} | {rel} |")
    return "\n".join(lines) + "\n"


def plot(rows, path: Path, title: str, unit: str) -> None:
    import matplotlib

    matplotlib.use("Agg")
    import matplotlib.pyplot as plt

    fig, (a1, a2) = plt.subplots(1, 2, figsize=(10, 4))
    names = []
    for r in rows:
        n = f"{r['method']}:{r['fallback']}"
        if n not in names:
            names.append(n)
    for n in names:
        rs = [r for r in rows if f"{r['method']}:{r['fallback']}" == n]
        lv = [r["level"] for r in rs]
        a1.plot(lv, [100.0 * r["failures"] / r["trials"] for r in rs], "o-", label=n)
        a2.plot(lv, [r["progress"] for r in rs], "o-", label=n)
    a1.set_ylim(0, max(5.0, 1.1 * max(100.0 * r["failures"] / r["trials"] for r in rows)))
    a1.set_xlabel("perception error level (x the file's errors)")
    a1.set_ylabel("failed trials [%]")
    a2.set_xlabel("perception error level (x the file's errors)")
    a2.set_ylabel(f"progress [{unit}]")
    a1.grid(alpha=0.3)
    a2.grid(alpha=0.3)
    a2.legend(fontsize=7)
    import textwrap

    fig.suptitle(textwrap.fill(title, 150), fontsize=8)
    fig.tight_layout()
    fig.savefig(path, dpi=110)
    plt.close(fig)


def write(out: Path, rows, title: str, unit: str, spec: dict) -> str:
    md = markdown(rows, title, unit)
    (out / "perception.md").write_text(md)
    (out / "perception.json").write_text(json.dumps({"spec": spec, "rows": rows}, indent=1))
    plot(rows, out / "perception.png", title, unit)
    return md
