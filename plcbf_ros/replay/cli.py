"""`plcbf-replay BAG`: replay a recorded run through the core filter (offline) or into a live node (--ros)."""
from __future__ import annotations

import argparse
import json
import sys

from .offline import ReplayError, compare


def main(argv=None) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    ap = argparse.ArgumentParser(
        prog="plcbf-replay", description=__doc__.splitlines()[0],
        epilog="Prints one summary line, the commands that differ (if any), and one JSON line (bag, parameters, "
               "compared, matched, unmatched_nominal, missing_outputs, policy_mismatches, realigned, match_fraction, "
               "max_abs_error, tolerance, passed; with --ros also what the node did with the nominals sent). Exit "
               "code 0 when it ran (whatever the match; 1 with --check or --ros when it did not pass), 2 on an "
               "error (unreadable bag, missing topics or topics of other message types, bad parameters, a bag "
               "that does not fit them, no node ready over ROS).")
    ap.add_argument("bag", help="an MCAP file written by plcbf-launch (out/<scenario>-<time>/run.mcap) or "
                                "plcbf-record")
    ap.add_argument("--params", default=None, metavar="FILE",
                    help="the safety_filter parameters file to replay with, over those recorded in the bag (default: "
                         "the recorded ones, written by plcbf-launch or by plcbf-record from the running node; a "
                         "bare name is also looked up in config/)")
    ap.add_argument("--tol", type=float, default=1e-9,
                    help="largest |u_node - u_replayed| (per input) that counts as identical (default 1e-9)")
    ap.add_argument("--report", default=None, metavar="FILE", help="also write the comparison as JSON to FILE")
    ap.add_argument("--check", action="store_true",
                    help="exit code 1 unless every compared command is identical within --tol, with the same "
                         "selected policy, and no nominal after the first answer went unanswered")
    ap.add_argument("--override", action="append", default=[], metavar="KEY=VALUE",
                    help="replace one filter parameter (VALUE is YAML: alpha=0.3, library_count=8); repeatable")
    ros = ap.add_argument_group("over ROS (--ros: play the bag's inputs into a live safety_filter node and "
                                "compare its /cmd and /diagnostics; exit code 1 unless it passed, as --check)")
    ros.add_argument("--ros", action="store_true", help="replay over ROS instead of through the core filter")
    ros.add_argument("--spawn", action="store_true",
                     help="start the node (python -m plcbf_ros.nodes.safety_filter) with the bag's recorded "
                          "parameters (or --params, with --override) on a private localhost DDS domain; "
                          "without it, a node you started on ROS_DOMAIN_ID answers")
    ros.add_argument("--rate", type=float, default=1.0, help="playback speed: 2 plays twice as fast (default 1)")
    ros.add_argument("--clock", action="store_true",
                     help="publish /clock from the bag's log times (the node needs use_sim_time: true; --spawn "
                          "sets it), so that its timeouts follow the bag's time")
    ros.add_argument("--free-run", action="store_true",
                     help="play strictly at the recorded pace; by default each nominal waits for its answer "
                          "before the replay plays on (lockstep: with --clock the node then sees the bag's timing "
                          "even when it or the replay is slower than the recording)")
    ros.add_argument("--answer-timeout", type=float, default=None, metavar="S",
                     help="seconds to wait for an answer: of each nominal in lockstep, and after the last "
                          "message (default 5)")
    ros.add_argument("--ready-timeout", type=float, default=None, metavar="S",
                     help="seconds for the node to come up and subscribe (default 300: the quadrotor compiles slowly)")
    ros.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID of the spawned node and the replay")
    ros.add_argument("--log-dir", default=None, metavar="DIR", help="keep the spawned node's log and parameters here")
    args = ap.parse_args(argv)
    if not args.ros and (args.spawn or args.clock or args.free_run or args.rate != 1.0):
        ap.error("--spawn, --clock, --free-run and --rate replay over ROS: add --ros")
    configure_cpu_runtime()
    enable_x64()
    from ..config import ConfigError
    from ..ros.bag import BagError

    try:
        overrides = _overrides(args.override)
        if args.ros:
            from . import over_ros

            report = over_ros.replay_ros(args.bag, args.params, args.tol, overrides, spawn=args.spawn,
                                           rate=args.rate, clock=args.clock, lockstep=not args.free_run,
                                           domain_id=args.domain_id,
                                           **{k: v for k, v in (("ready_timeout", args.ready_timeout),
                                                                ("answer_timeout", args.answer_timeout))
                                              if v is not None}, log_dir=args.log_dir)
        else:
            report = compare(args.bag, args.params, args.tol, overrides=overrides)
        res = report.as_dict()
        if args.report:
            with open(args.report, "w") as fh:
                json.dump(res, fh, indent=2)
    except (ReplayError, ConfigError, BagError) as exc:
        print(f"plcbf-replay: error: {exc}", file=sys.stderr)
        return 2
    except Exception as exc:    # never a traceback: one line naming what failed
        print(f"plcbf-replay: error: {type(exc).__name__}: {exc}", file=sys.stderr)
        return 2
    print(f"replayed {res['compared']} commands{' over ROS' if args.ros else ''}: {res['matched']} identical "
          f"(|du| <= {args.tol}), max |du| {res['max_abs_error']:.3g} ({res['unmatched_nominal']} without a "
          f"replayable nominal); parameters {res['parameters']}")
    if report.differences or not report.passed or args.ros:
        print(report.summary())
    print(json.dumps({k: v for k, v in res.items() if k not in ("differences", "selected")}))
    return 1 if (args.check or args.ros) and not report.passed else 0


def _overrides(items) -> dict:
    """{key: value} of --override KEY=VALUE (VALUE parsed as YAML)."""
    import yaml

    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        if not sep or not key.strip():
            raise ReplayError(f"--override {item!r}: expected KEY=VALUE (e.g. alpha=0.3)")
        try:
            out[key.strip()] = yaml.safe_load(value)
        except yaml.YAMLError as exc:
            raise ReplayError(f"--override {item!r}: the value is not YAML ({exc})") from None
    return out


if __name__ == "__main__":
    sys.exit(main())
