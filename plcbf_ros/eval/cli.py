"""`plcbf-eval <scenario>`: closed-loop evaluations without ROS transport (paper Tables I-II)."""
from __future__ import annotations

import argparse
import sys


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="plcbf-eval", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="scenario", required=True)
    hw = sub.add_parser("highway", help="Table I: highway with black ice")
    hw.add_argument("--trials", type=int, default=50, help="layouts per row (default 50, the paper's); every row runs the same ones")
    hw.add_argument("--seed", type=int, default=0, help="layout k is sampled from default_rng([seed, k]) (default 0)")
    hw.add_argument("--out", default="out/highway_eval", help="output folder: results.md, results.json, trials.json (default out/highway_eval)")
    hw.add_argument("--workers", type=int, default=1, help="worker processes (default 1; at most the core count is useful)")
    hw.add_argument("--vref", type=float, default=10.0, help="MPCC target speed and initial speed [m/s]")
    hw.add_argument("--methods", nargs="*", default=None,
                    help="rows to run, by method (pl_cbf, pcbf, mps, gatekeeper, backup_cbf) or display name, "
                         "optionally :fallback, e.g. mps gatekeeper:stop PL-CBF (default: all 13 rows of Table I)")
    hw.add_argument("--planner", choices=("mpcc", "lane_keep"), default="mpcc", help="nominal planner (default mpcc, the paper's)")
    hw.add_argument("--steps", type=int, default=280, help="steps per trial (0.05 s each; 280 = the paper's 14 s)")
    hw.add_argument("--sweep-vref", action="store_true",
                    help="compute the closed-loop v_ref^max column instead (bisection on 0.25 m/s, every layout "
                         "must pass the full closed loop; writes vref_max.json)")
    hw.add_argument("--vref-offline", action="store_true",
                    help="compute the paper's offline v_ref^max instead (worst-case clearance of each fallback "
                         "from the friction transition; writes vref_max_offline.json)")
    hw.add_argument("--plot", action="store_true", help="also draw the Fig. 2-like plot (highway.png)")
    hw.add_argument("--plot-trial", type=int, default=0, help="layout drawn by --plot (default 0)")
    qd = sub.add_parser("quadrotor", help="Table II: warehouse quadrotor")
    qd.add_argument("--trials", type=int, default=100, help="warehouse trials per row (default 100, the paper's)")
    qd.add_argument("--seed", type=int, default=0, help="trial k is sampled from default_rng([seed, k]) (default 0)")
    qd.add_argument("--first-trial", type=int, default=0, help="trials first .. first + trials - 1 (to split a run)")
    qd.add_argument("--out", default="out/quadrotor_eval", help="output folder: results.md, results.json, trials.json (default out/quadrotor_eval)")
    qd.add_argument("--workers", type=int, default=1, help="worker processes (default 1; at most the core count is useful)")
    qd.add_argument("--policies", default="4,8,16,32,64", help="comma-separated P (headings; |Pi| = P + 1)")
    qd.add_argument("--stop-variant", default="", help="P values also run with stop added (|Pi| = P + 2)")
    qd.add_argument("--baselines", default="mps,gatekeeper,backup_cbf,pcbf,mi_mpc",
                    help="comma-separated baseline methods (retrace fallback; MI-MPC over P headings + nominal); "
                         "'' for none")
    qd.add_argument("--mi-mpc-policies", type=int, default=64, help="P of the MI-MPC row (the paper: 64)")
    qd.add_argument("--mi-mpc-trials", type=int, default=None,
                    help="run the MI-MPC row on the first N trials only (it is ~100x slower per step)")
    qd.add_argument("--methods", nargs="*", default=None,
                    help="subset of the rows, by method or display name with optional :fallback, e.g. mps PL-CBF:P=64")
    qd.add_argument("--steps", type=int, default=350, help="steps per trial (0.05 s each)")
    qd.add_argument("--sensing-range", type=float, default=13.0,
                    help="dynamic obstacles reach the filter within this surface distance [m] (inf: all, as the "
                         "research code)")
    qd.add_argument("--plot", action="store_true", help="also draw the Fig. 3-like top view")
    qd.add_argument("--plot-trial", type=int, default=0, help="trial drawn by --plot (default 0)")
    args = ap.parse_args(argv)
    from ..precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()
    if args.scenario == "highway":
        from .highway_eval import main_highway

        return main_highway(args)
    if args.scenario == "quadrotor":
        from .quadrotor_eval import main_quadrotor

        return main_quadrotor(args)
    return 2


if __name__ == "__main__":
    sys.exit(main())
