"""Benchmark of the MPCC nominal planner: one command() call (RTI-SQP: linearisation + OSQP).

    .venv/bin/python bench/mpcc_step.py [--steps 280] [--mu 1.0]

Closed loop on the obstacle-free highway from 1 m off the lane centre; the first (compiling) call
is excluded. Ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np



def main(argv=None) -> int:
    from plcbf_ros.precision import configure_cpu_runtime, enable_x64

    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--steps", type=int, default=280)
    ap.add_argument("--mu", type=float, default=1.0)
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    from plcbf_ros.scenarios.highway import HighwayWorld
    from plcbf_ros.scenarios.mpcc import MPCCPlanner

    world = HighwayWorld(obstacles=np.zeros((0, 7)), mu_dry=args.mu)
    planner = MPCCPlanner(v_ref=10.0)
    x = world.x0.copy()
    x[1] = 1.0
    ms = []
    for _ in range(args.steps):
        u = planner.command(x, 0.0, args.mu)
        ms.append(planner.solve_ms)
        x = world.step(x, u)
    ms = np.array(ms[1:])
    res = {"planner": "mpcc", "horizon": planner.horizon, "steps_timed": int(len(ms)), "mu": args.mu,
           "p50_ms": round(float(np.percentile(ms, 50)), 4), "p99_ms": round(float(np.percentile(ms, 99)), 4)}
    print(f"MPCC command(): p50 {res['p50_ms']} ms, p99 {res['p99_ms']} ms over {len(ms)} steps")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
