"""`make demo`: the double-integrator closed loop through the core PL-CBF filter (no ROS transport).

Runs the go-to-goal nominal alone (it drives through the disk) and through the filter, and prints
a summary of both.
"""
from __future__ import annotations

import argparse
import json
import sys

from ..precision import enable_x64


def run_double_integrator(config: str, steps: int) -> dict:
    from ..config import load_filter, resolve_path
    from ..scenarios.closed_loop import run_episode
    from ..scenarios.double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

    filt = load_filter(resolve_path(config, key="config"))
    world, planner = DoubleIntegratorWorld(), GoToGoalPlanner()
    alone = run_episode(world, planner, None, steps=steps)
    filtered = run_episode(world, planner, filt, steps=steps, stop_on_collision=False)
    return {
        "scenario": "double_integrator",
        "nominal_alone": {"collided": alone.collided, "min_clearance_m": round(float(alone.clearance.min()), 4),
                          "steps_to_collision": int(len(alone.u))},
        "filtered": {**filtered.summary(), "goal_reached": world.goal_reached(filtered.states[-1]),
                     "final_position": [round(float(v), 3) for v in filtered.states[-1][:2]]},
    }


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--config", default="double_integrator.yaml")
    ap.add_argument("--steps", type=int, default=800)
    args = ap.parse_args(argv)
    enable_x64()
    res = run_double_integrator(args.config, args.steps)
    a, f = res["nominal_alone"], res["filtered"]
    print("PL-CBF double integrator (paper Sec. VI-A), go-to-goal nominal through a 1 m disk")
    print(f"  nominal alone : collided={a['collided']} after {a['steps_to_collision']} steps "
          f"(min clearance {a['min_clearance_m']} m)")
    print(f"  with PL-CBF   : collided={f['collided']} min clearance {f['min_clearance_m']:.3f} m, "
          f"goal_reached={f['goal_reached']} at {f['final_position']}, intervening on {f['interventions']}/{f['steps']} "
          f"commands, "
          f"filter p50 {f['filter_ms_p50']:.3f} ms p99 {f['filter_ms_p99']:.3f} ms")
    print(f"  selected_policy counts: {f['selected_counts']}")
    print(json.dumps(res))
    return 0 if not f["collided"] else 1


if __name__ == "__main__":
    sys.exit(main())
