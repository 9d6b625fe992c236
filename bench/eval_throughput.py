"""Evaluation throughput: Table II trials per second, per-trial process pool vs batched Monte Carlo.

    python bench/eval_throughput.py [--method PL-CBF --fallback P=64 --trials 20 --steps 350 --workers 2]

Runs the same trials of one Table II row twice in this run: with the per-trial runner
(experiments/quadrotor/trial.run_trial in a pool of ``--workers`` processes, each compiling its own
filter) and with experiments/quadrotor/batched.py (all trials in one vmapped filter call per step, one
process). Prints the wall times (compilation included: a campaign pays it once per process), trials per
second, the ratio, and whether the two agree trial by trial (failure, steps, certificate-lost steps, final position to 1e-6 m).
"""
from __future__ import annotations

import argparse
import time

import numpy as np


def main() -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--method", default="PL-CBF", help="Table II row's method (display name; default PL-CBF)")
    ap.add_argument("--fallback", default="P=64", help="the row's fallback (default P=64)")
    ap.add_argument("--trials", type=int, default=20, help="trials (default 20)")
    ap.add_argument("--steps", type=int, default=350, help="steps per trial (default 350, the paper's)")
    ap.add_argument("--workers", type=int, default=2, help="pool processes (default 2)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args()
    from plcbf_ros.precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()
    from plcbf_ros.config import resolve_path
    from plcbf_ros.experiments.quadrotor import batched as batched_mc, trial as qe

    config_dir = str(resolve_path("quadrotor.yaml", key="config").parent)
    jobs = [(args.method, args.fallback, t, args.seed, args.steps, 13.0) for t in range(args.trials)]
    t0 = time.perf_counter()
    pooled = sorted(qe._parallel(jobs, config_dir, args.workers, None), key=lambda r: r.trial)
    t_pool = time.perf_counter() - t0
    t0 = time.perf_counter()
    batched = batched_mc.run_row(args.method, args.fallback, range(args.trials), args.seed, args.steps, 13.0,
                                 config_dir)
    t_batch = time.perf_counter() - t0
    agree = [a.failure == b.failure and a.steps == b.steps and a.infeasible_steps == b.infeasible_steps
             and np.allclose(a.final_xy, b.final_xy, atol=1e-6) for a, b in zip(pooled, batched)]
    print(f"{args.method}:{args.fallback}, {args.trials} trials x {args.steps} steps")
    print(f"  pool ({args.workers} workers): {t_pool:7.1f} s  {args.trials / t_pool:6.3f} trials/s")
    print(f"  batched (1 process):  {t_batch:7.1f} s  {args.trials / t_batch:6.3f} trials/s")
    print(f"  ratio batched/pool throughput: {t_pool / t_batch:.2f}")
    print(f"  trial-by-trial agreement: {sum(agree)}/{len(agree)}"
          + ("" if all(agree) else f" (differ: {[r.trial for r, ok in zip(pooled, agree) if not ok]})"))
    return 0 if all(agree) else 1


if __name__ == "__main__":
    raise SystemExit(main())
