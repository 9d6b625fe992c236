"""Table II of the paper (warehouse quadrotor): PL-CBF with P headings vs the baselines.

Each trial samples the 45 dynamic obstacles of one warehouse (scenarios.quadrotor, seeded by
[seed, trial]); every method runs the same trials with the same world, the waypoint nominal planner
and the filter functions the ROS node uses, for 350 steps (17.5 s) or until the first collision.
Sensing is enforced (13 m). A trial fails on collision (true geometry, airframe radius 1.0 m). It is
counted ``infeasible`` when at some step no policy was certified (every H_T <= 0: the certificate was
lost), whether or not it then collided; the paper's "Collision/Infeasible" column is
``fail_or_infeasible``. Steps with a certified policy but an infeasible CBF-QP are ``qp_fallback``
(the policy's own control is applied, Alg. 1).

Methods (``method:fallback`` strings of results.json):
  PL-CBF:P=<n>       P headings + the waypoint nominal (|Pi| = P + 1, the paper's rows)
  PL-CBF+stop:P=<n>  P headings + stop + nominal (|Pi| = P + 2, the research code's library)
  PCBF:retrace       the single retrace fallback (paper Sec. II-B: the same machinery, one policy)
  MPS:retrace, gatekeeper:retrace, Backup CBF:retrace
                     the switching and Backup CBF baselines with the same retrace fallback
                     (config/quadrotor_baseline_library.yaml; gatekeeper's nominal phase: the waypoint nominal)
  MI-MPC:P=<n>       our mixed-integer formulation over the P headings + nominal: PL-CBF's selection
                     without the CBF decay condition (the paper names MI-MPC but gives no formulation)
  <stem>:params=<path>  a node parameters file evaluated as it is (``--params FILE``), named after the file

Progress is part of the result: per row the mean waypoints reached (of 8), the route progress [m] (of
160), the mean speed and the steps in fallback (status != OK) besides the certificate-lost steps.
"""
from __future__ import annotations

import dataclasses
import json
from pathlib import Path

import numpy as np

from .. import UsageError
from .trial import BASELINES, TrialResult, fallback_label, init_worker, params_row, row_method_key, run_trial
from ..campaign import (JobFailure, Progress, TrialStream, engine_from_args, failures_markdown, plan_lines, run_jobs,
                   split_failures)

# Paper Table II (collision or infeasible / 100; ms per step on an Apple M4)
PAPER = {"MPS:retrace": (77, 5.605), "gatekeeper:retrace": (68, 32.257), "Backup CBF:retrace": (74, 96.621),
         "PCBF:retrace": (79, 15.474),
         "MI-MPC:P=64": (73, 688.230), "PL-CBF:P=4": (8, 15.043), "PL-CBF:P=8": (6, 15.503),
         "PL-CBF:P=16": (5, 16.989), "PL-CBF:P=32": (3, 19.886), "PL-CBF:P=64": (0, 27.986)}
# rows whose paper figure belongs to another formulation of the same name
OTHER = {"MI-MPC": " (the paper's formulation, not ours)"}


def methods_for(policies, stop_variant, baselines=("pcbf",), mi_mpc_policies: int = 64) -> list:
    """Table rows: the baselines (in the paper's order), then PL-CBF with each P (and the +stop variant)."""
    from ..rows import DISPLAY

    unknown = [b for b in baselines if b not in BASELINES]
    if unknown:
        raise UsageError(f"--baselines: unknown {unknown} (known: {list(BASELINES)})")
    out = [(DISPLAY[b], f"P={mi_mpc_policies}" if b == "mi_mpc" else "retrace") for b in BASELINES if b in baselines]
    out += [("PL-CBF", f"P={p}") for p in policies]
    out += [("PL-CBF+stop", f"P={p}") for p in stop_variant]
    return out


def _parallel(jobs, config_dir, workers, progress, engine=None, stream=None):
    # sorted by method so each worker reuses its compiled filter; results (or JobFailures) in job order
    return run_jobs(run_trial, jobs, init_worker, (config_dir,), workers or 1, progress,
                    sort_key=lambda j: (j[0], j[1], j[2]), engine=engine, stream=stream)


def failure_record(f: JobFailure) -> dict:
    """trials.json entry of a job that produced no result (worker died / raised on every attempt)."""
    method, fallback, trial, *_ = f.job
    return {"method": method, "fallback": fallback, "trial": trial, "error": f.error, "attempts": f.attempts}


def summarize(results: list, methods, failed=()) -> list:
    """One row per method; ``failed`` (JobFailures) adds each row's ``errors`` (trials without a result)."""
    rows = []
    for method, fallback in methods:
        rs = sorted((r for r in results if r.method == method and r.fallback == fallback), key=lambda r: r.trial)
        if not rs:
            continue
        errors = sum(f.job[0] == method and f.job[1] == fallback for f in failed)
        ms = np.concatenate([np.asarray(r.ms) for r in rs if r.ms]) if any(r.ms for r in rs) else np.zeros(1)
        rows.append({
            "method": method, "fallback": fallback, "trials": len(rs),
            "policies": None if not fallback.startswith("P=") else int(fallback[2:]) + (2 if "+stop" in method else 1),
            "failures": sum(r.failure is not None for r in rs),
            "collisions": sum(r.failure == "collision" for r in rs),
            "infeasible": sum(r.infeasible_steps > 0 for r in rs),
            "fail_or_infeasible": sum((r.failure is not None) or r.infeasible_steps > 0 for r in rs),
            "qp_fallback": sum(r.qp_fallback_steps > 0 for r in rs),
            "infeasible_steps": int(sum(r.infeasible_steps for r in rs)),
            "qp_fallback_steps": int(sum(r.qp_fallback_steps for r in rs)),
            "steps": int(sum(r.steps for r in rs)),
            "min_clearance_p5": float(np.percentile([r.min_clearance for r in rs], 5)),
            "mean_waypoint_index": float(np.mean([r.waypoint_index for r in rs])),
            "mean_waypoints_reached": float(np.mean([r.waypoints_reached for r in rs])),
            "mean_progress_m": float(np.mean([r.progress_m for r in rs])),
            "mean_speed": float(np.mean([r.mean_speed for r in rs])),
            "goal_reached": sum(r.goal_step >= 0 for r in rs),
            "fallback_steps": int(sum(r.fallback_steps for r in rs)),
            "max_sensed": int(max(r.max_sensed for r in rs)),
            "dropped_steps": int(sum(r.dropped_steps for r in rs)),
            "nearest_dropped_m": float(min(r.nearest_dropped for r in rs)),
            "failed_trials": [r.trial for r in rs if r.failure is not None],
            "ms_p50": float(np.percentile(ms, 50)), "ms_mean": float(np.mean(ms)), "ms_p99": float(np.percentile(ms, 99)),
            "errors": errors,
        })
    return rows


def table_markdown(rows) -> str:
    lines = ["| Algorithm | Fallback (\\|Pi\\|) | Collision | Infeasible trials (certificate lost; steps) | "
             "Collision or infeasible | QP-fallback trials | Fallback steps | Waypoints reached (of 8) | "
             "Route progress [m] (of 160) | Goal reached | Mean speed [m/s] | paper: coll./inf. | "
             "Time p50 / mean [ms] | paper [ms] |",
             "|---|---|---|---|---|---|---|---|---|---|---|---|---|---|"]
    for r in rows:
        key = f"{r['method']}:{r['fallback']}"
        paper = PAPER.get(key)
        n = r["trials"]
        fb = fallback_label(r["fallback"]) + (f" ({r['policies']})" if r["policies"] else "")
        lines.append(f"| {r['method']} | {fb} | {r['collisions']}/{n} | {r['infeasible']}/{n} ({r['infeasible_steps']}/"
                     f"{r['steps']}) | {r['fail_or_infeasible']}/{n} ({100.0 * r['fail_or_infeasible'] / n:.1f}%) | "
                     f"{r['qp_fallback']}/{n} | {r['fallback_steps']}/{r['steps']} | "
                     f"{r['mean_waypoints_reached']:.2f} | {r['mean_progress_m']:.1f} | {r['goal_reached']}/{n} | "
                     f"{r['mean_speed']:.2f} | {'' if paper is None else f'{paper[0]}/100' + OTHER.get(r['method'], '')} | "
                     f"{r['ms_p50']:.3f} / {r['ms_mean']:.3f} | {'' if paper is None else f'{paper[1]:.3f}'} |")
    return "\n".join(lines) + "\n"


def _batched(methods, jobs, config_dir, perception=None) -> list:
    """Every row's trials in one vmapped closed loop per row (experiments/quadrotor/batched.py), in this process
    (``perception``: a perception spec every trial runs under)."""
    import time as _time

    from ...methods.batch import batched_methods
    from ..perception_spec import split_robust
    from .batched import run_row

    batched = batched_methods()
    out = []
    for m, fb in methods:
        if row_method_key(m, split_robust(fb)[0]) not in batched:
            raise UsageError(f"--batched: row {m}:{fb} has no batched step (batched: {list(batched)}); "
                             "leave it out with --methods or --baselines")
        trials = [j[2] for j in jobs if (j[0], j[1]) == (m, fb)]
        seed, steps, sensing = next(j[3:] for j in jobs if (j[0], j[1]) == (m, fb))
        t0 = _time.perf_counter()
        rs = run_row(m, fb, trials, seed, steps, sensing, config_dir, perception)
        print(f"  {m}:{fb}: {len(rs)} trials batched in {_time.perf_counter() - t0:.1f} s, "
              f"{sum(r.failure is not None for r in rs)} failed", flush=True)
        out += rs
    return out


def _audit_rows(rows, args, config_dir, out) -> None:
    """--audit: every failed trial of every row (experiments/audit.py), into OUT/audit.md and OUT/audit.json."""
    from ..audit import audit_markdown, class_counts
    from .audit import audit_row

    mds, data = [], []
    for r in rows:
        if not r["failed_trials"]:
            continue
        print(f"audit {r['method']}:{r['fallback']}: {len(r['failed_trials'])} failed trial(s)", flush=True)
        audits = audit_row(r["method"], r["fallback"], r["failed_trials"], args.seed, args.steps,
                           float(args.sensing_range), config_dir)
        title = f"{r['method']}:{fallback_label(r['fallback'])}"
        mds.append(audit_markdown(audits, title))
        data.append({"title": title, "counts": class_counts(audits), "failures": audits})
    (out / "audit.md").write_text("\n".join(mds) if mds else "No failed trial.\n")
    (out / "audit.json").write_text(json.dumps(data, indent=1))
    print(f"wrote {out / 'audit.md'}, {out / 'audit.json'}")


def main_quadrotor(args) -> int:
    from ...config import resolve_path

    config_dir = str(resolve_path("quadrotor.yaml", key="config").parent)
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    policies = [int(v) for v in str(args.policies).split(",") if v]
    stop_variant = [int(v) for v in str(args.stop_variant).split(",") if v]
    for p in policies + stop_variant:
        if p < 1:
            raise UsageError(f"--policies: every P must be >= 1, got {p}")
    from ..rows import select

    baselines = [b for b in str(args.baselines).split(",") if b]
    methods = select(methods_for(policies, stop_variant, baselines, int(args.mi_mpc_policies)), args.methods)
    methods += [params_row(f) for f in (getattr(args, "params", None) or [])]
    if not methods:
        raise UsageError("plcbf-eval quadrotor: no rows (--policies '', --baselines '' and no --params)")
    first = int(getattr(args, "first_trial", 0))
    mi_trials = args.trials if args.mi_mpc_trials is None else min(args.trials, int(args.mi_mpc_trials))
    jobs = [(m, fb, t, args.seed, args.steps, float(args.sensing_range)) for (m, fb) in methods
            for t in range(first, first + (mi_trials if m == "MI-MPC" else args.trials))]
    engine = engine_from_args(args)
    where = engine.describe() if engine is not None else f"{args.workers or 1} worker(s)"
    print(f"plcbf-eval quadrotor: {len(methods)} rows, {len(jobs)} episodes of up to {args.steps} steps, "
          f"{where}, results in {out}/", flush=True)
    which = "--methods" if args.methods is not None else "--policies, --stop-variant, --baselines, --params"
    for line in plan_lines("quadrotor", methods, len(jobs), args.steps, args.workers or 1, which):
        print(line, flush=True)

    def describe(r):
        tag = "ok" if r.failure is None else r.failure
        return (f"{r.method}:{r.fallback} trial {r.trial:3d} -> {tag}, no certified policy in {r.infeasible_steps} "
                f"of {r.steps} steps")

    if getattr(args, "perception", None):
        return _perception(args, methods, jobs, config_dir, out)
    if getattr(args, "batched", False):
        results, failed = _batched(methods, jobs, config_dir), []
    else:
        progress = Progress(len(jobs), describe)
        stream = TrialStream(out / "trials.jsonl", TrialResult, resume=getattr(args, "resume", False))
        try:
            results, failed = split_failures(_parallel(jobs, config_dir, args.workers, progress, engine, stream))
        finally:
            stream.close()
            progress.close()
    rows = summarize(results, methods, failed)
    (out / "results.json").write_text(json.dumps(rows, indent=2))
    (out / "trials.json").write_text(json.dumps([dataclasses.asdict(r) | {"ms": None} for r in results] +
                                                [failure_record(f) for f in failed], indent=1))
    sensing = "none (every obstacle known from step 0)" if not np.isfinite(args.sensing_range) else \
        f"{args.sensing_range:g} m enforced"
    md = (f"Warehouse quadrotor, {args.trials} trials ({first}..{first + args.trials - 1}, seed {args.seed}, {args.steps} steps of 0.05 s, sensing range "
          f"{sensing}, {f'workers {args.workers or 1}' if engine is None else engine.describe()})\n\n"
          + table_markdown(rows) + failures_markdown(failed))
    (out / "results.md").write_text(md)
    print(md)
    print(f"wrote {out / 'results.md'}, {out / 'results.json'}, {out / 'trials.json'}")
    if getattr(args, "audit", False):
        _audit_rows(rows, args, config_dir, out)
    if args.plot and policies:
        from .plot import plot_fig3

        plot_fig3(out / "quadrotor_fig3.png", Path(config_dir), args.seed, args.plot_trial, max(policies),
                  steps=args.steps, sensing_range=float(args.sensing_range))
        print(f"plot: {out / 'quadrotor_fig3.png'}")
    return 0


def _perception(args, methods, jobs, config_dir, out) -> int:
    """The rows, each also with the file's robust margin (PL-CBF-like rows: fallback + '+robust'), under the
    perception file at each level, batched: perception.md/.json/.png."""
    from ...models.quadrotor import STATE_NAMES
    from ..perception_sweep import sweep_rows, write
    from ..perception_spec import ROBUST, at_scale, copy_as_robust, load_spec, parse_scales

    spec = load_spec(args.perception, STATE_NAMES)
    scales = parse_scales(args.perception_scales)
    rows_in = []
    for m, fb in methods:
        rows_in.append((m, fb))
        if row_method_key(m, fb) in ("pl_cbf", "pcbf"):
            rows_in.append((m, fb + ROBUST))
    jobs = [(m, fb + ROBUST, *j[2:]) for (m, fb) in methods for j in jobs if (j[0], j[1]) == (m, fb)] + list(jobs)
    levels = {}
    for s in scales:
        print(f"plcbf-eval quadrotor --perception {spec['file']} level {s:g}: {len(rows_in)} rows", flush=True)
        if s == 0:          # the +robust rows are their own rows exactly: copied, not run again
            results = _batched(methods, jobs, config_dir, at_scale(spec, s))
            results += copy_as_robust(results, [r for r in rows_in if r not in methods])
        else:
            results = _batched(rows_in, jobs, config_dir, at_scale(spec, s))
        levels[s] = (summarize(results, rows_in), results)
    rows = sweep_rows(levels, "progress_m")
    for r in rows:
        r["fallback"] = fallback_label(r["fallback"])
    sensing = "none" if not np.isfinite(args.sensing_range) else f"{args.sensing_range:g} m"
    title = (f"Warehouse quadrotor under the perception model {spec['file']}, levels {args.perception_scales} "
             f"({args.trials} trials of seed {args.seed}, {args.steps} steps, sensing {sensing}, batched); "
             "progress = mean route progress")
    print(write(out, rows, title, "m", spec))
    print(f"wrote {out / 'perception.md'}, {out / 'perception.json'}, {out / 'perception.png'}")
    return 0
