"""Per-step time of every safety-filter method on the same recorded inputs, ending with one JSON line.

    .venv/bin/python bench/methods_step.py --scenario highway [--rounds 5 --steps 200]
    .venv/bin/python bench/methods_step.py --scenario quadrotor

The inputs (state, snapshot, nominal, plan/path) are recorded from a PL-CBF closed loop
(bench/filter_step.py's scenario_inputs). The methods are built by name from the scenario's config
(single-fallback methods with the paper's fallback: stop on the highway, retrace on the quadrotor;
MI-MPC and PL-CBF with the paper's library: 4 policies / 64 headings + nominal) and timed in
interleaved rounds (every method once per round, ``--steps`` steps each), so a change of machine
load hits all of them alike. Prints each method's p50 over all rounds and its ratio to PL-CBF's p50
from the same rounds. Every method sees the same inputs open loop (not its own closed loop), and
gatekeeper is reset before each round.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np


from plcbf_ros.precision import configure_cpu_runtime, enable_x64  # noqa: E402

METHODS = ("pl_cbf", "pcbf", "mps", "gatekeeper", "backup_cbf", "mi_mpc")


def overrides_for(scenario: str, method: str) -> dict:
    backup = "retrace" if scenario == "quadrotor" else "stop"
    ov = {"method": method}
    if method in ("pcbf", "mps", "gatekeeper", "backup_cbf"):
        ov["backup_policy"] = backup
    if method == "gatekeeper":
        ov["nominal_policy"] = "nominal"
    if scenario == "quadrotor":
        if method in ("pcbf", "mps", "gatekeeper", "backup_cbf"):
            ov["library_file"] = "quadrotor_baseline_library.yaml"
        if method not in ("pl_cbf", "pcbf"):
            ov["verify_step"] = None
        if method in ("pl_cbf", "mi_mpc"):
            ov["library_file"] = "quadrotor_library.yaml"     # the paper's library, P = 64
            ov["library_count"] = 64
    return ov


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--scenario", choices=("double_integrator", "highway", "quadrotor"), default="highway")
    ap.add_argument("--rounds", type=int, default=5, help="interleaved rounds (every method once per round)")
    ap.add_argument("--steps", type=int, default=200, help="timed steps per method per round")
    ap.add_argument("--methods", default=",".join(METHODS))
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    from filter_step import machine, scenario_inputs

    _, inputs = scenario_inputs(args.scenario, {})
    from plcbf_ros.config import load_filter

    cfg = Path(__file__).resolve().parents[1] / "config" / {"double_integrator": "double_integrator.yaml",
                                                             "highway": "highway.yaml",
                                                             "quadrotor": "quadrotor_paper.yaml"}[args.scenario]
    methods = [m for m in args.methods.split(",") if m]
    filters, compile_s = {}, {}
    for m in methods:
        ov = overrides_for(args.scenario, m)
        if args.scenario == "double_integrator":
            ov = {k: v for k, v in ov.items() if k in ("method", "backup_policy", "nominal_policy")}
        f = load_filter(cfg, overrides=ov)
        t0 = time.perf_counter()
        f.step(*inputs[0])
        compile_s[m] = time.perf_counter() - t0
        filters[m] = f
    ms = {m: [] for m in methods}
    for r in range(args.rounds):
        for m in methods:
            f = filters[m]
            f.reset()
            for k in range(args.steps):
                a = inputs[(r * args.steps + k) % len(inputs)]
                t = time.perf_counter()
                f.step(*a)
                ms[m].append((time.perf_counter() - t) * 1e3)
    ref = float(np.median(ms["pl_cbf"])) if "pl_cbf" in ms else None
    rows = {}
    for m in methods:
        p50 = float(np.median(ms[m]))
        rows[m] = {"p50_ms": round(p50, 4), "p99_ms": round(float(np.percentile(ms[m], 99)), 4),
                   "ratio_to_pl_cbf": None if ref is None else round(p50 / ref, 3),
                   "compile_s": round(compile_s[m], 2), "policies": len(filters[m].policy_names)}
        print(f"{args.scenario}: {m:<11s} p50 {p50:8.3f} ms  p99 {rows[m]['p99_ms']:8.3f} ms  "
              f"x{rows[m]['ratio_to_pl_cbf']} of pl_cbf  (compile {compile_s[m]:.1f} s)", file=sys.stderr)
    print(json.dumps({"scenario": args.scenario, "rounds": args.rounds, "steps_per_round": args.steps,
                      "methods": rows, "machine": machine()}), flush=True)
    return 0


if __name__ == "__main__":
    sys.exit(main())
