"""`plcbf-replay <run.mcap>`: re-run the core filter over a recorded episode and compare commands.

Walks the bag in log-time order keeping the latest state, obstacles, friction, plan and path (as the
node's input supervision would), runs SafetyFilter.step on every nominal command, and compares
with the command the node reported for that same nominal in its /diagnostics (status ok; fallbacks
depend on the node's input timing, not on the filter). The filter is a pure function of its
inputs, so a replay reproduces the node unless the bag's message order differs from what the node
saw (recorder and node receive independently). Prints a summary and one JSON line.
"""
from __future__ import annotations

import argparse
import json
import sys

import numpy as np


def replay(bag_path, params_path, tol: float = 1e-9) -> dict:
    from ..core.config import load_filter, resolve_path
    from ..core.snapshot import make_snapshot
    from ..ros import conversions as conv
    from ..ros.bag import read_bag

    filt = load_filter(resolve_path(str(params_path), key="--params"))
    names = filt.spec.model.state_names
    x = obstacles = plan = path = None
    mu = 1.0
    replayed = {}         # nominal command (exact floats) -> replayed filtered command
    recorded = []         # (nominal, cmd) pairs from the node's diagnostics
    for topic, _type, _t, msg in read_bag(bag_path, topics=["/state", "/obstacles", "/friction", "/nominal_plan",
                                                            "/nominal_path", "/nominal_cmd", "/diagnostics"]):
        if topic == "/state":
            x = conv.state_from_joint_state(msg, names)
        elif topic == "/obstacles":
            obstacles = conv.obstacles_from_cloud(msg)
        elif topic == "/friction":
            mu = float(msg.data)
        elif topic == "/nominal_plan":
            plan = conv.plan_from_msg(msg, filt.m)
        elif topic == "/nominal_path":
            path = conv.path_from_msg(msg, len(filt.spec.model.position_indices))
        elif topic == "/nominal_cmd" and x is not None and obstacles is not None:
            u_nom = conv.command_from_msg(msg, filt.m)
            snap = make_snapshot(obstacles, mu, filt.spec.max_obstacles,
                                 reference_position=x[list(filt.spec.model.position_indices)])
            replayed[tuple(float(v) for v in u_nom)] = filt.step(x, snap, u_nom, plan, path)[0]
        elif topic == "/diagnostics":
            for st in msg.status:
                vals = {kv.key: kv.value for kv in st.values}
                if "nominal" in vals and "cmd" in vals and vals.get("status_code") == "0":
                    recorded.append((tuple(float(v) for v in vals["nominal"].split(",")),
                                     np.array([float(v) for v in vals["cmd"].split(",")])))
    compared = matched = 0
    worst = 0.0
    skipped = 0
    for u_nom, u_node in recorded:       # the node's OK commands (fallbacks depend on its input timing)
        if u_nom not in replayed:
            skipped += 1
            continue
        err = float(np.max(np.abs(u_node - replayed[u_nom])))
        compared += 1
        matched += err <= tol
        worst = max(worst, err)
    return {"bag": str(bag_path), "compared": compared, "matched": matched, "unmatched_nominal": skipped,
            "match_fraction": matched / compared if compared else 0.0, "max_abs_error": worst, "tolerance": tol}


def main(argv=None) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    ap = argparse.ArgumentParser(prog="plcbf-replay", description=__doc__.splitlines()[0])
    ap.add_argument("bag")
    ap.add_argument("--params", default="double_integrator.yaml", help="the filter's parameters file")
    ap.add_argument("--tol", type=float, default=1e-9)
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    res = replay(args.bag, args.params, args.tol)
    print(f"replayed {res['compared']} commands: {res['matched']} identical (|du| <= {args.tol}), "
          f"max |du| {res['max_abs_error']:.3g} ({res['unmatched_nominal']} without a replayable nominal)")
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    sys.exit(main())
