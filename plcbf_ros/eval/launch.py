"""`plcbf-launch <scenario>`: simulator, nominal planner and safety filter as separate processes.

There is no `ros2 launch` in the PyPI wheels, so this is our own launcher. It isolates the run on
its own DDS domain (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), records every topic
into DIR/run.mcap with an in-process recorder, stops every process cleanly at the end of the
episode (or on Ctrl-C), and writes DIR/summary.json and DIR/run.png.
"""
from __future__ import annotations

import argparse
import json
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np

from .launch_report import Progress, progress_line, status_counts, summary_lines
from .replay import RUN_METADATA, run_metadata

NODE_MODULES = {"simulator": "plcbf_ros.nodes.simulator", "nominal_planner": "plcbf_ros.nodes.nominal_planner",
                "safety_filter": "plcbf_ros.nodes.safety_filter"}


def isolated_env(domain_id=None) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else 1 + (os.getpid() % 200))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def _start(name, args, env, out: Path):
    log = open(out / f"{name}.log", "w")
    cmd = [sys.executable, "-m", NODE_MODULES[name], "--ros-args", *args]
    proc = subprocess.Popen(cmd, env=env, stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    return proc, log


# The filter first, while its inputs still flow: stopping the planner (or the simulator) first made the
# filter log a stale nominal (ERROR) in its last moments, a false alarm at the end of every demo.
STOP_ORDER = ("safety_filter", "nominal_planner", "simulator")


def _stop(procs, timeout=8.0):
    """SIGINT each process in STOP_ORDER and wait for it before the next (SIGKILL after ``timeout``)."""
    for name in sorted(procs, key=lambda n: STOP_ORDER.index(n) if n in STOP_ORDER else len(STOP_ORDER)):
        p, log = procs[name]
        if p.poll() is None:
            try:
                os.killpg(p.pid, signal.SIGINT)
            except ProcessLookupError:
                pass
        try:
            p.wait(timeout)
        except subprocess.TimeoutExpired:
            os.killpg(p.pid, signal.SIGKILL)
            p.wait()
        log.close()
    return {n: p.returncode for n, (p, _) in procs.items()}


def filter_args(params: Path) -> list:
    """The safety_filter's --ros-args: the params file, and its folder as config_dir (rclpy does not tell a
    node its params file, so file names in it are resolved from there first), unless the file sets one."""
    from ..core.config import load_yaml, node_parameters

    args = ["--params-file", str(params)]
    try:
        own = "config_dir" in node_parameters(load_yaml(params), "safety_filter", str(params))
    except ValueError:        # the node reports a broken file itself
        own = False
    return args if own else args + ["-p", f"config_dir:={params.resolve().parent}"]


def _input_box(params: Path):
    """(input names, lower, upper) of the params file's model, for the plot; None if it cannot be built."""
    try:
        from ..core.config import load_yaml, node_parameters
        from ..models import make_model

        block = node_parameters(load_yaml(params), "safety_filter", str(params))
        model = make_model(block["model"], **(block.get("model_params") or {}))
        return list(model.input_names), np.asarray(model.u_min, float), np.asarray(model.u_max, float)
    except Exception:
        return None


def _diag_values(msg) -> dict:
    for st in msg.status:
        if "safety_filter" in st.name or "PL-CBF" in st.name:
            return {kv.key: kv.value for kv in st.values} | {"_level": st.level[0] if isinstance(st.level, bytes) else int(st.level)}
    return {}


def run(scenario: str, out: Path, duration: float, params_file=None, rate_factor: float = 1.0,
        max_steps=None, domain_id=None, quiet=False, seed: int = -1) -> dict:
    """Run one episode over ROS; returns the summary dict (also written to out/summary.json)."""
    from ..core.config import resolve_path
    from ..scenarios import get_scenario

    sc = get_scenario(scenario)
    out.mkdir(parents=True, exist_ok=True)
    sim_path = out / "sim_summary.json"
    sim_path.unlink(missing_ok=True)          # a previous run's summary must not end this one
    params = resolve_path(params_file or sc.filter_config, key="--params")
    env = isolated_env(domain_id)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from nav_msgs.msg import Path as PathMsg
    from rclpy.serialization import deserialize_message  # noqa: F401
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64, Float64MultiArray, String

    from ..ros.recorder import Recorder

    world = sc.world(seed)
    steps_cap = int(max_steps if max_steps is not None else round(duration / world.dt))
    rclpy.init()
    traj, diags, selected = [], [], []

    def on_message(topic, decode):
        if topic == "/state":
            x = np.asarray(decode().position, float)
            # Before the first command the simulator republishes its initial state every tick (time stands
            # still): keep one, so that traj[k] is the state at k dt.
            if not traj or rec.received["/cmd"] > 0 or not np.array_equal(x, traj[-1]):
                traj.append(x)
        elif topic == "/diagnostics":
            v = _diag_values(decode())
            if "cmd" in v:        # when it was answered: the simulated time of the newest state (the plot's x)
                v["_t"] = max(0, len(traj) - 1) * world.dt
            if "solve_time_ms" in v or "status_code" in v:
                diags.append(v)
        elif topic.endswith("selected_policy"):
            selected.append(decode().data)

    topics = {"/state": JointState, "/obstacles": PointCloud2, "/friction": Float64, "/nominal_cmd": Float64MultiArray,
              "/nominal_plan": Float64MultiArray, "/nominal_path": PathMsg, "/cmd": Float64MultiArray,
              "/diagnostics": DiagnosticArray, "/safety_filter/selected_policy": String,
              "/simulator/clearance": Float64}
    rec = Recorder(out / "run.mcap", topics, on_message=on_message)
    try:       # what plcbf-replay needs to rebuild this filter (eval/replay.py)
        rec.bag.add_metadata(RUN_METADATA, run_metadata(scenario, params, seed))
    except Exception as exc:  # noqa: BLE001 - the node reports bad parameters itself
        rec.bag.add_metadata(RUN_METADATA, {"scenario": scenario, "params_file": str(params),
                                            "error": f"parameters not recorded: {exc}"})
    progress = Progress()
    procs = {}
    interrupted = False
    failure = None
    t_start = time.monotonic()
    try:
        if not quiet:
            print("  starting safety_filter: imports, then the JIT compile of its filter step (a few to 20 s)")
        procs["safety_filter"] = _start("safety_filter", filter_args(params), env, out)
        ready_by = time.monotonic() + 90.0     # imports + JIT warm-up; ready once it reports status
        while rec.received["/diagnostics"] == 0:
            rclpy.spin_once(rec, timeout_sec=0.1)
            if procs["safety_filter"][0].poll() is not None or time.monotonic() > ready_by:
                raise RuntimeError(f"safety_filter did not become ready; see {out / 'safety_filter.log'}")
        # The simulator first: it publishes its initial state but only advances once commands flow, so
        # the recorder, once it has its state, records the episode from t = 0 (starting the planner
        # first let the loop run for a second before the recorder had matched the simulator).
        procs["simulator"] = _start("simulator", ["-p", f"scenario:={scenario}", "-p", f"max_steps:={steps_cap}",
                                                  "-p", f"layout_seed:={int(seed)}",
                                                  "-p", f"rate_factor:={float(rate_factor)}",
                                                  "-p", f"summary_path:={sim_path}"], env, out)
        ready_by = time.monotonic() + 60.0
        while rec.received["/state"] == 0:
            rclpy.spin_once(rec, timeout_sec=0.05)
            if procs["simulator"][0].poll() is not None or time.monotonic() > ready_by:
                raise RuntimeError(f"simulator did not publish a state; see {out / 'simulator.log'}")
        procs["nominal_planner"] = _start("nominal_planner", ["-p", f"scenario:={scenario}",
                                                              "-p", f"layout_seed:={int(seed)}",
                                                              "-p", "wait_for_subscribers:=2"], env, out)
        wall_limit = 60.0 + 2.0 * duration / rate_factor
        last_print = 0.0
        # The episode is over when the simulator has written its summary (it exits a little later).
        while procs["simulator"][0].poll() is None and not sim_path.exists():
            rclpy.spin_once(rec, timeout_sec=0.05)
            now = time.monotonic() - t_start
            dead = [n for n in ("safety_filter", "nominal_planner") if procs[n][0].poll() is not None]
            if dead:
                raise RuntimeError(f"{dead[0]} exited early (code {procs[dead[0]][0].returncode}); "
                                   f"see {out / (dead[0] + '.log')}")
            if now > wall_limit:
                raise RuntimeError(f"episode did not finish within {wall_limit:.0f} s")
            if not quiet and now - last_print >= 1.0:
                last_print = now
                progress.show(progress_line(scenario, now, len(traj), rec.received["/cmd"],
                                            next((d for d in reversed(diags) if "cmd" in d), None)))
        # Drain what is in flight (the last state's nominal and its answer): at least 0.1 s, at most 0.25 s
        # (a longer wait lets the filter's nominal_timeout expire before it is stopped).
        start = time.monotonic()
        while time.monotonic() - start < 0.25 and (time.monotonic() - start < 0.1
                                                   or rec.received["/cmd"] < rec.received["/nominal_cmd"]):
            rclpy.spin_once(rec, timeout_sec=0.02)
    except KeyboardInterrupt:
        interrupted = True
    except RuntimeError as exc:
        failure = str(exc)
        progress.end()
        print(f"  error: {failure}", file=sys.stderr)
    finally:
        codes = _stop(procs) if procs else {}
        for _ in range(10):
            rclpy.spin_once(rec, timeout_sec=0.02)
        rec.close()
        received, written, e2e, errors = dict(rec.received), rec.written, list(rec.e2e_ms), list(rec.errors)
        missed, startup_unanswered = rec.missed, rec.startup_unanswered
        rec.destroy_node()
        rclpy.try_shutdown()
    progress.end()
    sim = json.loads(sim_path.read_text()) if sim_path.exists() else {}
    solve = [float(d["solve_time_ms"]) for d in diags if "solve_time_ms" in d]
    commands = [d for d in diags if "cmd" in d]
    node_lat = [float(d["node_latency_ms"]) for d in diags if d.get("node_latency_ms", "n/a") != "n/a"]
    codes_seen = sorted({int(d["status_code"]) for d in diags if "status_code" in d})
    dropped = [int(d["obstacles_dropped"]) for d in diags if "obstacles_dropped" in d]
    summary = {
        "scenario": scenario,
        "collided": bool(sim.get("collided", True)),
        "min_clearance_m": sim.get("min_clearance_m"),
        "goal_reached": sim.get("goal_reached") if hasattr(world, "goal") else None,    # None: no goal
        "steps": sim.get("steps", 0),
        "commands": len(commands),
        "interventions": int(sum(d.get("intervening") == "True" for d in commands)),
        "filter_ms_p50": float(np.percentile(solve[1:], 50)) if len(solve) > 1 else None,
        "filter_ms_p99": float(np.percentile(solve[1:], 99)) if len(solve) > 1 else None,
        "node_latency_ms_p50": float(np.percentile(node_lat[1:], 50)) if len(node_lat) > 1 else None,
        "node_latency_ms_p99": float(np.percentile(node_lat[1:], 99)) if len(node_lat) > 1 else None,
        "e2e_ms_p50": float(np.percentile(e2e, 50)) if e2e else None,
        "e2e_ms_p99": float(np.percentile(e2e, 99)) if e2e else None,
        "missed_commands": int(missed),
        "startup_unanswered_nominals": int(startup_unanswered),
        "status_codes_seen": codes_seen,
        "status_counts": status_counts(diags),
        "obstacles_dropped_max": max(dropped) if dropped else 0,
        "messages_received": received,
        "messages_written": written,
        "recorder_errors": errors,
        "exit_codes": codes,
        "interrupted": interrupted,
        "error": failure,
        "wall_s": round(time.monotonic() - t_start, 2),
        "bag": str(out / "run.mcap"),
    }
    (out / "summary.json").write_text(json.dumps(summary, indent=2))
    try:
        from .plots import plot_run

        states = np.array(traj) if traj else np.zeros((0, len(world.state_names)))
        clearance = [world.clearance(x, k * world.dt) for k, x in enumerate(states)]     # the true one
        plot_run(out / "run.png", world, states, diags, selected, steps=sim.get("steps"), clearance=clearance,
                 input_box=_input_box(params))
        summary["plot"] = str(out / "run.png")
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
    except Exception as exc:  # a plot failure must not lose the run
        summary["plot_error"] = repr(exc)
    return summary


def main(argv=None) -> int:
    from ..scenarios import scenario_names

    ap = argparse.ArgumentParser(prog="plcbf-launch", description=__doc__.splitlines()[0])
    ap.add_argument("scenario", choices=scenario_names())
    ap.add_argument("--duration", type=float, default=40.0, help="episode length in simulated seconds")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default out/<scenario>-<time>)")
    ap.add_argument("--params", default=None, help="safety_filter parameters file (default config/<scenario>.yaml)")
    ap.add_argument("--rate-factor", type=float, default=1.0, help="simulated seconds per wall second")
    ap.add_argument("--seed", type=int, default=-1,
                    help="random obstacle layout (highway, quadrotor); -1: the default layout")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: derived from the pid)")
    args = ap.parse_args(argv)
    out = args.out or Path("out") / f"{args.scenario}-{time.strftime('%Y%m%d-%H%M%S')}"
    print(f"plcbf-launch {args.scenario}: simulator + nominal_planner + safety_filter, outputs in {out}")
    s = run(args.scenario, out, args.duration, args.params, args.rate_factor, domain_id=args.domain_id,
            seed=args.seed)
    if s["error"]:
        print(f"  FAILED: {s['error']}")
        return 1
    for line in summary_lines(s):
        print(line)
    print(f"  outputs: {out}/summary.json, {out}/run.mcap, {out}/run.png (node logs: {out}/*.log)")
    return 0 if not s["collided"] and not s["interrupted"] else 1


if __name__ == "__main__":
    sys.exit(main())
