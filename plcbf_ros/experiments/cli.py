"""`plcbf-eval <scenario>`: closed-loop evaluations without ROS transport (paper Tables I-II)."""
from __future__ import annotations

import argparse
import sys


def _slice_args(p) -> None:
    """Options shared by safe-sets and coverage: the slice, its start grid, the disk, the HJ kernel."""
    p.add_argument("--slice", default="vx=2,vy=0", help="the velocity slice of the start states [m/s] (default vx=2,vy=0)")
    p.add_argument("--x-range", type=float, nargs=2, default=(-10.0, 2.0), metavar=("MIN", "MAX"),
                   help="start positions x [m] (default -10 2)")
    p.add_argument("--y-range", type=float, nargs=2, default=(-4.0, 4.0), metavar=("MIN", "MAX"),
                   help="start positions y [m] (default -4 4)")
    p.add_argument("--step", type=float, default=0.25, help="start grid spacing [m] (default 0.25; the paper draws 1 m)")
    p.add_argument("--obstacle-radius", type=float, default=1.0, help="disk radius at the origin [m] (default 1.0, the research code's)")
    p.add_argument("--robot-radius", type=float, default=None,
                   help="override the params' robot_radius [m] (the disk R = obstacle + robot radius is used by the "
                        "filter, the kernel and the collision test alike)")
    p.add_argument("--hj-points", type=int, default=41, help="HJ grid nodes per axis of the 4-D kernel (default 41)")
    p.add_argument("--kernel-cache", default="out/hj_kernel", help="folder of the cached 4-D kernels (default out/hj_kernel)")


def _perception_args(p, scenario: str) -> None:
    """--perception and --perception-scales of an evaluation (experiments/perception_spec.py)."""
    p.add_argument("--perception", default=None, metavar="FILE",
                   help=f"run every trial under this perception model (e.g. config/{scenario}_perception.yaml: noisy, "
                        "late, biased estimates; the rows ending in +robust add its robust margin); writes "
                        "perception.md/.json/.png")
    p.add_argument("--perception-scales", default="1", metavar="S,S,...",
                   help="with --perception: the levels, each multiplying every error and bound of the file "
                        "(default 1; e.g. 0,0.5,1,2 for a curve; 0 = exact perception)")


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="plcbf-eval", description=__doc__.splitlines()[0])
    sub = ap.add_subparsers(dest="scenario", required=True)
    hw = sub.add_parser("highway", help="Table I: highway with black ice")
    hw.add_argument("--trials", type=int, default=50, help="layouts per row (default 50, the paper's); every row runs the same ones")
    hw.add_argument("--seed", type=int, default=0, help="layout k is sampled from default_rng([seed, k]) (default 0)")
    hw.add_argument("--out", default="out/highway_eval", help="output folder: results.md, results.json, trials.json (default out/highway_eval)")
    hw.add_argument("--workers", type=int, default=None,
                    help="worker processes (default 1; at most the core count is useful); with --ray the CPUs of a "
                         "local Ray (default all cores) or the most trials in flight on a cluster")
    hw.add_argument("--ray", action="store_true", help="run the trials as Ray tasks (a local Ray unless --ray-address)")
    hw.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="run on an existing Ray cluster, e.g. HEAD_IP:6379 (implies --ray)")
    hw.add_argument("--resume", action="store_true",
                    help="keep the trials already in OUT/trials.jsonl and run only the others (same arguments)")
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
    hw.add_argument("--per-layout", action="store_true",
                    help="with --sweep-vref: every layout's own closed-loop v_ref^max on --vref-grid (default "
                         "10:20:0.5; an upward scan to each layout's first failure; writes vref_max_layouts.json/.md, "
                         "every trial to trials.jsonl; --resume reuses them)")
    hw.add_argument("--vref-grid", default=None, metavar="START:STOP:STEP",
                    help="the speeds of --sweep-vref (default the paper's 0.25:10:0.25) and --physical-limit "
                         "(default 10:20:0.5)")
    hw.add_argument("--physical-limit", action="store_true",
                    help="compute every layout's physical limit instead: the highest v_ref on --vref-grid with an "
                         "escape (brute force, true model and friction; docs/highway_speed.md); writes "
                         "physical_limit.json/.md")
    hw.add_argument("--limit-search", choices=("bisect", "grid"), default="bisect",
                    help="--physical-limit: bisect per layout (assumes escaping is monotone in speed; default) or "
                         "evaluate every grid speed (checks it)")
    hw.add_argument("--library", default=None, metavar="FILE",
                    help="the policy library of the PL-CBF row (default highway.yaml's, config/highway_library.yaml)")
    hw.add_argument("--filter-set", action="append", default=None, metavar="KEY=VALUE",
                    help="set a filter parameter on every row (repeatable), e.g. friction_error_bound=0.75 "
                         "friction_floor=0.25: the rollouts assume ice everywhere")
    _perception_args(hw, "highway")
    hw.add_argument("--plot", action="store_true", help="also draw the Fig. 2-like plot (highway.png)")
    hw.add_argument("--plot-trial", type=int, default=0, help="layout drawn by --plot (default 0)")
    qd = sub.add_parser("quadrotor", help="Table II: warehouse quadrotor")
    qd.add_argument("--trials", type=int, default=100, help="warehouse trials per row (default 100, the paper's)")
    qd.add_argument("--seed", type=int, default=0, help="trial k is sampled from default_rng([seed, k]) (default 0)")
    qd.add_argument("--first-trial", type=int, default=0, help="trials first .. first + trials - 1 (to split a run)")
    qd.add_argument("--out", default="out/quadrotor_eval", help="output folder: results.md, results.json, trials.json (default out/quadrotor_eval)")
    qd.add_argument("--workers", type=int, default=None,
                    help="worker processes (default 1; at most the core count is useful); with --ray the CPUs of a "
                         "local Ray (default all cores) or the most trials in flight on a cluster")
    qd.add_argument("--ray", action="store_true", help="run the trials as Ray tasks (a local Ray unless --ray-address)")
    qd.add_argument("--ray-address", default=None, metavar="ADDR",
                    help="run on an existing Ray cluster, e.g. HEAD_IP:6379 (implies --ray)")
    qd.add_argument("--resume", action="store_true",
                    help="keep the trials already in OUT/trials.jsonl and run only the others (same arguments)")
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
    qd.add_argument("--params", action="append", default=None, metavar="FILE",
                    help="also evaluate this node parameters file as it is, as a row named after the file "
                         "(repeatable; with --policies '' --baselines '' only these rows run)")
    qd.add_argument("--steps", type=int, default=350,
                    help="steps per trial (0.05 s each; 350 = the paper's 17.5 s, which ends near waypoint 3 of 8; "
                         "the unfiltered nominal needs 983 steps to the goal, so 1200 completes the route)")
    qd.add_argument("--sensing-range", type=float, default=13.0,
                    help="dynamic obstacles reach the filter within this surface distance [m] (inf: every "
                         "obstacle known from step 0)")
    qd.add_argument("--audit", action="store_true",
                    help="audit every failed trial of every row afterwards (OUT/audit.md, OUT/audit.json; "
                         "see plcbf-eval audit)")
    qd.add_argument("--batched", action="store_true",
                    help="run every row's trials as one vmapped closed loop in this process "
                         "(experiments/quadrotor/batched.py; not MI-MPC; no stream/--resume; ms = the batch step / "
                         "trials)")
    _perception_args(qd, "quadrotor")
    qd.add_argument("--plot", action="store_true", help="also draw the Fig. 3-like top view")
    qd.add_argument("--plot-trial", type=int, default=0, help="trial drawn by --plot (default 0)")
    au = sub.add_parser("audit", help="collision audit of the failed trials of a row: avoidable? library or filter?")
    au.add_argument("audit_scenario", choices=("quadrotor", "highway"), metavar="SCENARIO",
                    help="quadrotor (Table II rows) or highway (Table I rows)")
    au.add_argument("--row", default=None,
                    help="the row, display:fallback (default PL-CBF:P=64 for quadrotor, PL-CBF:library for highway)")
    au.add_argument("--params", default=None, metavar="FILE", help="audit the row of this node parameters file instead")
    au.add_argument("--trials", type=int, default=100, help="trials searched for failures (default 100)")
    au.add_argument("--first-trial", type=int, default=0, help="trials first .. first + trials - 1")
    au.add_argument("--seed", type=int, default=0, help="trial k is sampled from default_rng([seed, k]) (default 0)")
    au.add_argument("--steps", type=int, default=None, help="steps per trial (default: the scenario's, 350 / 280)")
    au.add_argument("--sensing-range", type=float, default=None,
                    help="sensing range [m] (default: the scenario's, 13 / 30; inf: every obstacle known)")
    au.add_argument("--vref", type=float, default=10.0, help="highway: MPCC target speed and initial speed [m/s]")
    au.add_argument("--planner", choices=("mpcc", "lane_keep"), default="mpcc", help="highway: nominal planner")
    au.add_argument("--failed", default=None,
                    help="comma-separated trials to audit (skips the search for failures), e.g. 3,4,12")
    au.add_argument("--from-trials", default=None, metavar="TRIALS_JSON",
                    help="take the failed trials of the row from a trials.json of plcbf-eval quadrotor/highway "
                         "(same seed and steps)")
    au.add_argument("--out", default="out/audit", help="output folder: audit.md, audit.json (default out/audit)")
    ss = sub.add_parser("safe-sets", help="Fig. 1: each filter's safe set on the double-integrator slice vs the HJ kernel")
    ss.add_argument("--params", default="config/double_integrator.yaml",
                    help="double-integrator parameters file (its library is PL-CBF's; default config/double_integrator.yaml)")
    ss.add_argument("--out", default="out/safe_sets", help="output folder: fig1.md, fig1.json, fig1.png (default out/safe_sets)")
    _slice_args(ss)
    ss.add_argument("--traj-step", type=float, default=1.0, help="draw the closed loops of every TRAJ_STEP m (default 1, the paper's)")
    ss.add_argument("--steps", type=int, default=240, help="closed-loop steps per start (dt from the params; default 240 = 12 s)")
    ss.add_argument("--horizon", type=float, default=None, help="override the params' horizon [s]")
    ss.add_argument("--methods", nargs="*", default=list(("mps", "gatekeeper", "backup_cbf", "pcbf", "pl_cbf")),
                    help="columns (default: mps gatekeeper backup_cbf pcbf pl_cbf)")
    cv = sub.add_parser("coverage", help="a library's certified share of the HJ viability kernel (double integrator)")
    cv.add_argument("--params", default="config/double_integrator.yaml",
                    help="parameters file of the filter (default config/double_integrator.yaml)")
    cv.add_argument("--libraries", nargs="*", default=None,
                    help="library files to compare (default: the params' own library_file), e.g. "
                         "config/double_integrator_library.yaml config/double_integrator_library_plus.yaml")
    cv.add_argument("--out", default="out/coverage", help="output folder: coverage.md, coverage.json, coverage.png "
                                                          "(default out/coverage)")
    _slice_args(cv)
    args = ap.parse_args(argv)
    from . import ExperimentError

    try:
        return _run(args)
    except ExperimentError as exc:          # one line, as argparse reports a bad option
        print(exc, file=sys.stderr)
        return 1


def _run(args) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()
    if args.scenario == "highway":
        from .highway.evaluate import main_highway

        return main_highway(args)
    if args.scenario == "quadrotor":
        from .quadrotor.evaluate import main_quadrotor

        return main_quadrotor(args)
    if args.scenario == "audit":
        from .audit_cli import main_audit

        return main_audit(args)
    if args.scenario == "coverage":
        from .safe_sets.coverage import main_coverage

        return main_coverage(args)
    if args.scenario == "safe-sets":
        from .safe_sets.safe_sets import main_safe_sets

        return main_safe_sets(args)
    return 2

if __name__ == "__main__":
    sys.exit(main())
