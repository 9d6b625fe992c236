"""Table I of the paper (highway with black ice): PL-CBF vs the single-fallback baselines, no ROS transport.

Each trial samples one obstacle layout (scenarios.highway.sample_layout, seeded); every method
runs the same layouts with the same simulator, MPCC nominal planner and filter functions that the
ROS nodes use. A trial fails on collision, leaving the road or loss of control. It is counted
``infeasible`` when at some step the filter had no certified policy (every H_T <= 0: the
certificate was lost), whether or not it then failed; the paper's "Fail" column merges both
(``fail_or_infeasible``). Steps where a certified policy existed but the CBF-QP had no solution
in the input box are counted separately (``qp_fallback``): the certified policy's own control is
applied there (Alg. 1 fallback; the research code does the same and does not count it), so the
certificate is kept. ``any_fallback`` counts trials with either kind of step.

Methods (the ``method`` strings of results.json; plcbf_ros.methods by name):
  PL-CBF      with Pi = {stop, left, right, nominal}  (config/highway_library.yaml)
  MPS, gatekeeper, Backup CBF, PCBF
              each with a single fallback (``fallback`` = stop | left | right) picked from the same
              library by ``backup_policy``; gatekeeper's nominal phase is the library's ``nominal``
              (the MPCC plan). The paper gives MPS and gatekeeper with lane changes Fail counts but no
              v_ref^max ("not applicable backups" for binary nominal/backup switching); we run all 13 rows.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .. import CampaignError
from .trial import TrialResult, init_worker, run_trial
from ..campaign import (JobFailure, Progress, TrialStream, engine_from_args, failures_markdown, plan_lines, run_jobs,
                   split_failures)

FALLBACKS = ("stop", "left", "right")
METHODS = tuple((m, fb) for m in ("MPS", "gatekeeper", "Backup CBF", "PCBF") for fb in FALLBACKS) + (("PL-CBF", "library"),)
# rows under --perception: the single-fallback PCBF rows, PL-CBF, PL-CBF with the file's robust margin
PERCEPTION_METHODS = tuple(("PCBF", fb) for fb in FALLBACKS) + (("PL-CBF", "library"), ("PL-CBF", "library+robust"))
# Paper Table I: (fail / 50 at 10 m/s, v_ref^max [m/s] or None for N/A, ms per step on an Apple M4)
PAPER = {"MPS:stop": (40, 2.50, 2.612), "MPS:left": (36, None, 2.612), "MPS:right": (43, None, 2.612),
         "gatekeeper:stop": (40, 2.75, 4.143), "gatekeeper:left": (36, None, 4.143),
         "gatekeeper:right": (46, None, 4.143), "Backup CBF:stop": (30, 2.75, 24.789),
         "Backup CBF:left": (14, 5.00, 24.789), "Backup CBF:right": (16, 5.00, 24.789),
         "PCBF:stop": (40, 2.75, 5.286), "PCBF:left": (18, 4.50, 5.286), "PCBF:right": (11, 5.00, 5.286),
         "PL-CBF:library": (0, 10.00, 7.522)}
def run_trials(jobs, config_dir: str, planner: str = "mpcc", progress=None) -> list:
    """Run jobs sequentially in this process; returns TrialResults."""
    return run_jobs(run_trial, jobs, init_worker, (config_dir, planner), 1, progress)


def _parallel(jobs, config_dir, planner, workers, progress, engine=None, stream=None):
    # sorted by row so each worker reuses its compiled filters; results (or JobFailures) in job order
    return run_jobs(run_trial, jobs, init_worker, (config_dir, planner), workers or 1, progress,
                    sort_key=lambda j: (j[0], j[1], j[2]), engine=engine, stream=stream)


def failure_record(f: JobFailure) -> dict:
    """trials.json entry of a job that produced no result (worker died / raised on every attempt)."""
    method, fallback, trial, seed, v_ref, *_ = f.job
    return {"method": method, "fallback": fallback, "trial": trial, "v_ref": v_ref, "error": f.error,
            "attempts": f.attempts}


def summarize(results: list, methods=METHODS, failed=()) -> list:
    """One row per method; ``failed`` (JobFailures) adds each row's ``errors`` (trials without a result)."""
    rows = []
    for method, fallback in methods:
        rs = [r for r in results if r.method == method and r.fallback == fallback]
        if not rs:
            continue
        errors = sum(f.job[0] == method and f.job[1] == fallback for f in failed)
        ms = np.concatenate([np.asarray(r.ms) for r in rs if r.ms]) if any(r.ms for r in rs) else np.zeros(1)
        failures = [r for r in rs if r.failure is not None]
        rows.append({
            "method": method, "fallback": "library" if fallback == "library" else fallback,
            "v_ref": rs[0].v_ref, "trials": len(rs), "failures": len(failures),
            "infeasible": sum(r.infeasible_steps > 0 for r in rs),
            "fail_or_infeasible": sum((r.failure is not None) or r.infeasible_steps > 0 for r in rs),
            "qp_fallback": sum(r.qp_fallback_steps > 0 for r in rs),
            "any_fallback": sum(r.infeasible_steps > 0 or r.qp_fallback_steps > 0 for r in rs),
            "infeasible_steps": int(sum(r.infeasible_steps for r in rs)),
            "qp_fallback_steps": int(sum(r.qp_fallback_steps for r in rs)),
            "steps": int(sum(r.steps for r in rs)),
            "collisions": sum(r.failure == "collision" for r in failures),
            "off_road": sum(r.failure == "off_road" for r in failures),
            "loss_of_control": sum(r.failure == "loss_of_control" for r in failures),
            "ms_p50": float(np.percentile(ms, 50)), "ms_mean": float(np.mean(ms)), "ms_p99": float(np.percentile(ms, 99)),
            "errors": errors,
        })
    return rows


def table_markdown(rows, vmax=None, vmax_offline=None) -> str:
    """Table I: our figures and the paper's (Apple M4 times) side by side."""
    lines = ["| Algorithm | Fallback | Fail (collision / off-road / loss of control) | Infeasible trials "
             "(certificate lost) | QP-fallback trials (steps) | v_ref^max closed loop / offline [m/s] | "
             "Time p50 / mean [ms] | paper: Fail, v_ref^max, ms |",
             "|---|---|---|---|---|---|---|---|"]

    def speed(table, key):
        if not table or key not in table:
            return "-"
        return f"{table[key]:.2f}" if table[key] is not None else "< 0.25"

    for r in rows:
        fb = "Pi" if r["fallback"] == "library" else f"pi_{r['fallback']}"
        key = f"{r['method']}:{r['fallback']}"
        pct = 100.0 * r["failures"] / r["trials"]
        paper = PAPER.get(key)
        ptxt = "" if paper is None else (f"{paper[0]}/50, {'N/A' if paper[1] is None else f'{paper[1]:.2f}'}, "
                                         f"{paper[2]:.1f}")
        lines.append(f"| {r['method']} | {fb} | {r['failures']}/{r['trials']} ({pct:.1f}%) = {r['collisions']} / "
                     f"{r['off_road']} / {r['loss_of_control']} | {r['infeasible']}/{r['trials']} | "
                     f"{r['qp_fallback']}/{r['trials']} ({r['qp_fallback_steps']}/{r['steps']}) | "
                     f"{speed(vmax, key)} / {speed(vmax_offline, key)} | "
                     f"{r['ms_p50']:.3f} / {r['ms_mean']:.3f} | {ptxt} |")
    return "\n".join(lines) + "\n"


def sweep_vref(methods, layouts: int, seed: int, config_dir: str, planner: str, workers: int, progress,
               engine=None) -> dict:
    """Largest v_ref on the 0.25 m/s grid up to 10 m/s for which every layout passes (per method).

    Bisection on the grid, assuming that passing is monotone in speed (checked at the end: the
    reported speed passed and the next grid speed, if any, failed).
    """
    grid = [0.25 * k for k in range(1, 41)]
    out = {}
    for method, fallback in methods:
        cache = {}

        def passes(i):
            if i not in cache:
                jobs = [(method, fallback, t, seed, grid[i]) for t in range(layouts)]
                res, failed = split_failures(_parallel(jobs, config_dir, planner, workers, progress, engine))
                if failed:
                    raise CampaignError(f"--sweep-vref: {len(failed)} trial(s) failed to run at v_ref {grid[i]}: "
                                        f"{failed[0].error}")
                cache[i] = all(r.failure is None for r in res)      # pass = no collision, off-road, spin
            return cache[i]

        if passes(len(grid) - 1):
            out[f"{method}:{fallback}"] = grid[-1]
            continue
        lo, hi = -1, len(grid) - 1         # grid[hi] fails; grid[lo] passes (lo = -1: none known)
        while hi - lo > 1:
            mid = (lo + hi) // 2
            if passes(mid):
                lo = mid
            else:
                hi = mid
        out[f"{method}:{fallback}"] = grid[lo] if lo >= 0 else None
    return out


def main_highway(args) -> int:
    from ...config import resolve_path

    config_dir = str(resolve_path("highway.yaml", key="config").parent)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    from ..rows import select

    engine = engine_from_args(args)

    def describe(r):
        tag = "ok" if r.failure is None else r.failure
        return (f"{r.method}:{r.fallback} trial {r.trial:3d} v_ref {r.v_ref:5.2f} -> {tag}, no certified policy in "
                f"{r.infeasible_steps} of {r.steps} steps")

    if getattr(args, "perception", None):
        return _perception(args, config_dir, out, engine, describe)
    methods = select(METHODS, args.methods)
    if getattr(args, "vref_offline", False):
        from ...scenarios.highway import sample_layout
        from .vref_offline import offline_table

        layouts = [sample_layout(np.random.default_rng([args.seed, t])) for t in range(args.trials)]
        vmax = offline_table(methods, Path(config_dir), layouts)
        (out / "vref_max_offline.json").write_text(json.dumps(vmax, indent=2))
        print(json.dumps(vmax))
        return 0
    if args.sweep_vref:
        progress = Progress(None, describe)
        vmax = sweep_vref(methods, args.trials, args.seed, config_dir, args.planner, args.workers, progress, engine)
        progress.close()
        (out / "vref_max.json").write_text(json.dumps(vmax, indent=2))
        print(json.dumps(vmax))
        return 0
    jobs = [(m, fb, t, args.seed, args.vref, args.steps) for (m, fb) in methods for t in range(args.trials)]
    where = engine.describe() if engine is not None else f"{args.workers or 1} worker(s)"
    print(f"plcbf-eval highway: {len(methods)} rows x {args.trials} trials = {len(jobs)} episodes, "
          f"{where}, results in {out}/", flush=True)
    for line in plan_lines("highway", methods, len(jobs), args.steps, args.workers or 1,
                           "all of Table I; --methods picks some" if args.methods is None else "--methods"):
        print(line, flush=True)
    progress = Progress(len(jobs), describe)
    stream = TrialStream(out / "trials.jsonl", TrialResult, resume=getattr(args, "resume", False))
    try:
        results, failed = split_failures(_parallel(jobs, config_dir, args.planner, args.workers, progress,
                                                   engine, stream))
    finally:
        stream.close()
        progress.close()
    rows = summarize(results, methods, failed)
    vmax_path = out / "vref_max.json"
    vmax = json.loads(vmax_path.read_text()) if vmax_path.exists() else None
    off_path = out / "vref_max_offline.json"
    vmax_off = json.loads(off_path.read_text()) if off_path.exists() else None
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    (out / "trials.json").write_text(json.dumps([dataclasses.asdict(r) | {"ms": None} for r in results] +
                                                [failure_record(f) for f in failed], indent=1))
    md = (f"Highway with black ice, {args.trials} trials at v_ref = {args.vref} m/s (seed {args.seed}, "
          f"planner {args.planner}, sensing range 30 m)\n\n" + table_markdown(rows, vmax, vmax_off)
          + failures_markdown(failed))
    (out / "results.md").write_text(md)
    print(md)
    print(f"wrote {out / 'results.md'}, {out / 'results.json'}, {out / 'trials.json'}")
    if args.plot:
        from .plot import plot_trial

        plot_trial(out / "highway.png", config_dir, args.seed, args.plot_trial, args.vref, args.planner)
        print(f"plot: {out / 'highway.png'}")
    return 0


def _perception(args, config_dir, out, engine, describe) -> int:
    """The rows (default PERCEPTION_METHODS) under the perception file at each level: perception.md/.json/.png."""
    from ...models.vehicle import STATE_NAMES
    from ..perception_sweep import sweep_rows, write
    from ..perception_spec import at_scale, copy_as_robust, load_spec, parse_scales, split_robust
    from ..rows import select

    spec = load_spec(args.perception, STATE_NAMES)
    scales = parse_scales(args.perception_scales)
    methods = (select(list(dict.fromkeys(METHODS + PERCEPTION_METHODS)), args.methods) if args.methods
               else list(PERCEPTION_METHODS))
    levels = {}
    robust_rows = [(m, fb) for (m, fb) in methods if split_robust(fb)[1]]
    for s in scales:
        level_spec = at_scale(spec, s)
        run_rows = [r for r in methods if s > 0 or r not in robust_rows
                    or (r[0], split_robust(r[1])[0]) not in methods]
        jobs = [(m, fb, t, args.seed, args.vref, args.steps, level_spec) for (m, fb) in run_rows
                for t in range(args.trials)]
        print(f"plcbf-eval highway --perception {spec['file']} level {s:g}: {len(run_rows)} rows x {args.trials} "
              f"trials", flush=True)
        progress = Progress(len(jobs), describe)
        try:
            results, failed = split_failures(_parallel(jobs, config_dir, args.planner, args.workers, progress, engine))
        finally:
            progress.close()
        if failed:
            raise CampaignError(f"--perception: {len(failed)} trial(s) failed to run at level {s:g}: {failed[0].error}")
        if s == 0:
            results += copy_as_robust(results, [r for r in robust_rows if r not in run_rows])
        levels[s] = (summarize(results, methods), results)
    rows = sweep_rows(levels, "final_x")
    title = (f"Highway with black ice under the perception model {spec['file']}, levels {args.perception_scales} "
             f"({args.trials} layouts of seed {args.seed}, v_ref {args.vref} m/s, {args.steps} steps, planner "
             f"{args.planner}); progress = mean final x")
    print(write(out, rows, title, "m", spec))
    print(f"wrote {out / 'perception.md'}, {out / 'perception.json'}, {out / 'perception.png'}")
    return 0
