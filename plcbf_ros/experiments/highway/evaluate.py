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


def _parallel(jobs, config_dir, planner, workers, progress, engine=None, stream=None, library=None):
    # sorted by row so each worker reuses its compiled filters; results (or JobFailures) in job order;
    # library: (library file or None, {filter overrides}) or a library file
    lib, over = library if isinstance(library, tuple) else (library, {})
    return run_jobs(run_trial, jobs, init_worker, (config_dir, planner, lib, over), workers or 1, progress,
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


PAPER_GRID = tuple(0.25 * k for k in range(1, 41))      # the paper's sweep: 0.25 .. 10 m/s


def parse_grid(text: str) -> tuple:
    """'START:STOP:STEP' (STOP included) -> the grid of speeds, e.g. '10:20:0.5' -> 10, 10.5, ..., 20."""
    try:
        a, b, c = (float(v) for v in text.split(":"))
    except ValueError:
        raise CampaignError(f"--vref-grid: START:STOP:STEP, not {text!r}") from None
    if c <= 0 or b < a:
        raise CampaignError(f"--vref-grid {text}: STEP > 0 and STOP >= START")
    n = int(round((b - a) / c))
    return tuple(round(a + c * k, 9) for k in range(n + 1) if a + c * k <= b + 1e-9)


def parse_overrides(items) -> dict:
    """['friction_error_bound=0.75', ...] -> {'friction_error_bound': 0.75}: filter parameters (YAML values)."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key:
            raise CampaignError(f"--filter-set: KEY=VALUE, not {item!r}")
        out[key.strip()] = yaml.safe_load(value)
    return out


def sweep_vref(methods, layouts: int, seed: int, config_dir: str, planner: str, workers: int, progress,
               engine=None, grid=PAPER_GRID, library=None) -> dict:
    """Largest v_ref on the grid (default the paper's, 0.25 m/s steps up to 10 m/s) for which every layout
    passes (per method).

    Bisection on the grid, assuming that passing is monotone in speed (checked at the end: the
    reported speed passed and the next grid speed, if any, failed).
    """
    grid = list(grid)
    out = {}
    for method, fallback in methods:
        cache = {}

        def passes(i):
            if i not in cache:
                jobs = [(method, fallback, t, seed, grid[i]) for t in range(layouts)]
                res, failed = split_failures(_parallel(jobs, config_dir, planner, workers, progress, engine,
                                                       library=library))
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


def sweep_vref_layouts(method: str, fallback: str, layouts: int, seed: int, config_dir: str, planner: str,
                       workers: int, progress, grid, engine=None, library=None, stream=None) -> list:
    """The closed-loop v_ref^max of every layout: the highest grid speed at which the layout's trial passes
    (no collision, off-road, loss of control), and so does every grid speed below it from grid[0] (an upward
    scan: all still-passing layouts run at the next speed, a layout stops at its first failure; no
    monotonicity assumed). Per layout {'trial', 'vref_max' (None: fails at grid[0]), 'failed_at',
    'failure' (at failed_at; None: passed the whole grid)}. ``stream`` (a TrialStream): every trial's
    TrialResult is appended to it as it finishes (and, resumed, the trials it holds are not run again)."""
    out = [{"trial": t, "vref_max": None, "failed_at": None, "failure": None} for t in range(layouts)]
    open_ = list(range(layouts))
    for v in grid:
        if not open_:
            break
        jobs = [(method, fallback, t, seed, float(v)) for t in open_]
        res, failed = split_failures(_parallel(jobs, config_dir, planner, workers, progress, engine, stream,
                                               library))
        if failed:
            raise CampaignError(f"--per-layout: {len(failed)} trial(s) failed to run at v_ref {v}: {failed[0].error}")
        for r in res:
            if r.failure is None:
                out[r.trial]["vref_max"] = float(v)
            else:
                out[r.trial].update(failed_at=float(v), failure=r.failure)
        open_ = [r.trial for r in res if r.failure is None]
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
    library = getattr(args, "library", None)
    if library and Path(library).is_file():
        library = str(Path(library).resolve())
    library = (library, parse_overrides(getattr(args, "filter_set", None) or []))
    if getattr(args, "physical_limit", False):
        return _physical_limit(args, out)
    if args.sweep_vref and getattr(args, "per_layout", False):
        return _per_layout(args, methods, config_dir, out, engine, describe, library)
    if args.sweep_vref:
        progress = Progress(None, describe)
        grid = parse_grid(args.vref_grid) if getattr(args, "vref_grid", None) else PAPER_GRID
        vmax = sweep_vref(methods, args.trials, args.seed, config_dir, args.planner, args.workers, progress, engine,
                          grid, library)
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
                                                   engine, stream, library))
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
          f"planner {args.planner}, sensing range 30 m"
          + (f", library {Path(library[0]).name}" if library[0] else "")
          + (f", filter {library[1]}" if library[1] else "") + ")\n\n" + table_markdown(rows, vmax, vmax_off)
          + failures_markdown(failed))
    (out / "results.md").write_text(md)
    print(md)
    print(f"wrote {out / 'results.md'}, {out / 'results.json'}, {out / 'trials.json'}")
    if args.plot:
        from .plot import plot_trial

        plot_trial(out / "highway.png", config_dir, args.seed, args.plot_trial, args.vref, args.planner)
        print(f"plot: {out / 'highway.png'}")
    return 0


LIMIT_GRID = "10:20:0.5"


def _physical_limit(args, out) -> int:
    """--physical-limit: physical_limit.json / .md (experiments/highway/physical_limit.py)."""
    from ...scenarios.highway import sample_layout
    from .physical_limit import HORIZON_S, physical_limit

    grid = parse_grid(args.vref_grid or LIMIT_GRID)
    layouts = [sample_layout(np.random.default_rng([args.seed, t])) for t in range(args.trials)]
    print(f"plcbf-eval highway --physical-limit: {args.trials} layouts of seed {args.seed}, grid {grid[0]:g} .. "
          f"{grid[-1]:g} m/s ({len(grid)} speeds), search {args.limit_search}", flush=True)
    r = physical_limit(layouts, grid, search=args.limit_search, progress=lambda m: print(m, flush=True))
    rows = [{"trial": t, "limit": r.limit[t], "highest_escape": r.highest_escape[t],
             "obstacles": [[float(o[0]), float(o[1])] for o in layouts[t]],
             "evaluated": {f"{v:g}": {"escapes": e, "example": ex, "ref_x": rx}
                           for v, (e, ex, rx) in sorted(r.evaluated[t].items())}} for t in range(args.trials)]
    doc = {"seed": args.seed, "grid": list(grid), "search": r.search, "family_size": r.family_size,
           "horizon_s": HORIZON_S, "non_monotone": r.non_monotone(), "layouts": rows}
    (out / "physical_limit.json").write_text(json.dumps(doc, indent=1))
    lines = [f"Physical limit, {args.trials} layouts of seed {args.seed} (grid {grid[0]:g} .. {grid[-1]:g} m/s, "
             f"step {grid[1] - grid[0] if len(grid) > 1 else 0:g}; {r.family_size} maneuvers, {HORIZON_S:g} s; search "
             f"{r.search})", "", "| Layout | Obstacles (x, y) [m] | Limit [m/s] | Escapes at the limit | Example |",
             "|---|---|---|---|---|"]
    for t, row in enumerate(rows):
        lim = row["limit"]
        at = row["evaluated"].get(f"{lim:g}") if lim is not None else None
        obs = ", ".join(f"({x:.1f}, {y:g})" for x, y in row["obstacles"])
        lines.append(f"| {t} | {obs} | {'< ' + format(grid[0], 'g') if lim is None else format(lim, 'g')} | "
                     f"{at['escapes'] if at else 0} | {at['example'] if at else '-'} |")
    lim = [v for v in r.limit if v is not None]
    if lim:
        lines += ["", f"limit: min {min(lim):g}, median {float(np.median(lim)):g}, max {max(lim):g} m/s; "
                  f"{len(r.limit) - len(lim)} layout(s) below {grid[0]:g}"]
    if r.search == "grid":
        lines.append(f"non-monotone layouts (an escape above the limit): {r.non_monotone() or 'none'}")
    md = "\n".join(lines) + "\n"
    (out / "physical_limit.md").write_text(md)
    print(md)
    print(f"wrote {out / 'physical_limit.md'}, {out / 'physical_limit.json'}")
    return 0


def _per_layout(args, methods, config_dir, out, engine, describe, library) -> int:
    """--sweep-vref --per-layout: every layout's closed-loop v_ref^max (vref_max_layouts.json / .md)."""
    grid = parse_grid(args.vref_grid or LIMIT_GRID)
    doc = {"seed": args.seed, "grid": list(grid), "planner": args.planner, "library": library[0],
           "filter_set": library[1], "rows": {}}
    lines = []
    # every trial of the scan (final_x, clearance, uncertified steps, ...), kept across --resume
    stream = TrialStream(out / "trials.jsonl", TrialResult, resume=getattr(args, "resume", False))
    for method, fallback in methods:
        key = f"{method}:{fallback}"
        print(f"plcbf-eval highway --sweep-vref --per-layout {key}: {args.trials} layouts of seed {args.seed}, "
              f"grid {grid[0]:g} .. {grid[-1]:g} m/s", flush=True)
        progress = Progress(None, describe)
        try:
            res = sweep_vref_layouts(method, fallback, args.trials, args.seed, config_dir, args.planner,
                                     args.workers, progress, grid, engine, library, stream)
        finally:
            progress.close()
        doc["rows"][key] = res
        lines += [f"### {key}" + (f" ({Path(library[0]).name})" if library[0] else "")
                  + (f", {library[1]}" if library[1] else ""), "",
                  "| Layout | v_ref^max [m/s] | First failure |", "|---|---|---|"]
        for r in res:
            v = "< " + format(grid[0], "g") if r["vref_max"] is None else format(r["vref_max"], "g")
            lines.append(f"| {r['trial']} | {v} | "
                         f"{'-' if r['failed_at'] is None else format(r['failed_at'], 'g') + ' m/s: ' + r['failure']} |")
        lines.append("")
    stream.close()
    (out / "vref_max_layouts.json").write_text(json.dumps(doc, indent=1))
    md = "\n".join(lines)
    (out / "vref_max_layouts.md").write_text(md)
    print(md)
    print(f"wrote {out / 'vref_max_layouts.md'}, {out / 'vref_max_layouts.json'}")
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
