"""`plcbf-eval audit <scenario>`: find the failed trials of one table row and audit each (experiments/audit.py)."""
from __future__ import annotations

import json
import time
from pathlib import Path

import numpy as np

from .audit import audit_markdown, class_counts

DEFAULTS = {"quadrotor": {"row": "PL-CBF:P=64", "steps": 350, "sensing": 13.0},
            "highway": {"row": "PL-CBF:library", "steps": 280, "sensing": 30.0}}


def _row(args) -> tuple:
    if args.params:
        if args.audit_scenario != "quadrotor":
            raise ValueError("--params: only for the quadrotor")
        from .quadrotor.trial import params_row

        return params_row(args.params)
    method, _, fallback = (args.row or DEFAULTS[args.audit_scenario]["row"]).partition(":")
    if not fallback:
        raise ValueError(f"--row {args.row!r}: give display:fallback, e.g. PL-CBF:P=64")
    return method, fallback


def failed_trials(scenario: str, method: str, fallback: str, trials, seed: int, steps: int, sensing: float,
                  config_dir, v_ref: float = 10.0, planner: str = "mpcc") -> list:
    """The trials of the row that failed (quadrotor: the batched runner where the method has one)."""
    if scenario == "quadrotor":
        from ..methods.batch import BATCHED_METHODS
        from .quadrotor import trial as qt

        if qt.row_method_key(method, fallback) in BATCHED_METHODS:
            from .quadrotor.batched import run_row

            rs = run_row(method, fallback, trials, seed, steps, sensing, config_dir)
        else:
            qt.init_worker(str(config_dir))
            rs = [qt.run_trial((method, fallback, t, seed, steps, sensing)) for t in trials]
    else:
        from .highway import trial as ht

        ht.init_worker(str(config_dir), planner)
        rs = [ht.run_trial((method, fallback, t, seed, v_ref, steps)) for t in trials]
    return [r.trial for r in rs if r.failure is not None]


def main_audit(args) -> int:
    from ..config import resolve_path

    sc = args.audit_scenario
    d = DEFAULTS[sc]
    steps = args.steps or d["steps"]
    sensing = d["sensing"] if args.sensing_range is None else float(args.sensing_range)
    method, fallback = _row(args)
    config_dir = resolve_path(f"{sc}.yaml", key="config").parent
    trials = range(args.first_trial, args.first_trial + args.trials)
    t0 = time.perf_counter()
    if args.failed is not None:
        failed = [int(v) for v in str(args.failed).split(",") if v]
        how = "given"
    elif args.from_trials:
        recs = json.loads(Path(args.from_trials).read_text())
        failed = sorted(r["trial"] for r in recs if r.get("method") == method and r.get("fallback") == fallback
                        and r.get("failure") is not None and r["trial"] in trials)
        how = f"from {args.from_trials}"
    else:
        failed = failed_trials(sc, method, fallback, trials, args.seed, steps, sensing, config_dir, args.vref,
                               args.planner)
        how = f"found in {time.perf_counter() - t0:.0f} s"
    print(f"plcbf-eval audit {sc} {method}:{fallback}: {len(failed)} failed trial(s) of {len(trials)} ({how}): "
          f"{failed}", flush=True)
    t1 = time.perf_counter()
    if sc == "quadrotor":
        from .quadrotor.audit import audit_row

        audits = audit_row(method, fallback, failed, args.seed, steps, sensing, config_dir)
    else:
        from .highway.audit import audit_row

        audits = audit_row(method, fallback, failed, args.seed, steps, args.vref, args.planner, config_dir)
    audit_s = time.perf_counter() - t1
    sensing_txt = "every obstacle known" if not np.isfinite(sensing) else f"sensing {sensing:g} m"
    title = (f"{method}:{fallback}, seed {args.seed}, trials {trials.start}..{trials.stop - 1}, {steps} steps, "
             f"{sensing_txt}")
    out = Path(args.out)
    out.mkdir(parents=True, exist_ok=True)
    md = audit_markdown(audits, title)
    (out / "audit.md").write_text(md)
    (out / "audit.json").write_text(json.dumps({"title": title, "method": method, "fallback": fallback,
                                                "seed": args.seed, "trials": [trials.start, trials.stop - 1],
                                                "steps": steps, "sensing_range": sensing, "failed": failed,
                                                "counts": class_counts(audits), "search_s": audit_s,
                                                "failures": audits}, indent=1, default=float))
    print(md)
    print(f"audited {len(audits)} failure(s) in {audit_s:.0f} s; wrote {out / 'audit.md'}, {out / 'audit.json'}")
    return 0
