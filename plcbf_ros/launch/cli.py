"""`plcbf-launch <scenario>`: simulator, nominal planner and safety filter as separate processes.

There is no `ros2 launch` in the PyPI wheels, so this is our own launcher. It isolates the run on
its own DDS domain (ROS_DOMAIN_ID, ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST), records every topic
into DIR/run.mcap with an in-process recorder, stops every process cleanly at the end of the
episode, and writes DIR/summary.json and DIR/run.png.

Faults around the nodes: a child that dies (a filter or planner at any time, a simulator before it
wrote its summary) or never becomes ready ends the run; the others are stopped, the bag is closed
(readable up to that moment) and summary.json's ``failure`` names the process, its exit code or
signal, the episode time and its log. SIGINT (Ctrl-C) and SIGTERM to the launcher stop the children
the same way and write summary.json with ``interrupted`` set. Exit status (``exit_status``): 0 the
episode ran and stayed safe, 1 it collided, 3 a node failed or the run could not finish, 128 + the
signal number when interrupted (130 SIGINT, 143 SIGTERM); 2 is argparse's usage error. The bag's chunk
is flushed to disk every FLUSH_PERIOD_S, so even a SIGKILL of the launcher leaves a run.mcap that
``read_bag(..., recover=True)`` reads up to that flush, and the children get SIGTERM when the launcher
dies (PR_SET_PDEATHSIG, Linux).

The planner: ours (``nominal_planner``, the scenario's), a user's program (``--planner CMD``: started
like the nodes, in the run's ROS domain, once the simulator publishes its state; its output goes to
DIR/planner.log and its exit mid-episode is a failure like ours), or none (``--no-planner``: the user
starts theirs in the printed domain; the simulator waits for the first command).
"""
from __future__ import annotations

import argparse
import json
import os
import shlex
import shutil
import signal
import sys
import time
import traceback
from pathlib import Path

import numpy as np

from .children import (Interrupted, NodeFailure, check_nodes, not_ready, signals_held, signals_interrupt,
                       start_command, start_node, stop_nodes)
from .report import (Progress, command_accounting, deadline_summary, join_lines, progress_line, status_counts,
                     summary_lines)
from .metadata import RUN_METADATA, run_metadata
from ..runtime import given

EXIT_OK, EXIT_COLLIDED, EXIT_FAILED = 0, 1, 3
FLUSH_PERIOD_S = 0.5       # the recorder's chunk is written to disk this often (BagWriter.flush)


def isolated_env(domain_id=None) -> dict:
    env = dict(os.environ)
    env["ROS_DOMAIN_ID"] = str(domain_id if domain_id is not None else 1 + (os.getpid() % 200))
    env["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    env.setdefault("PYTHONUNBUFFERED", "1")
    return env


def filter_args(params: Path, control_period=None, robot_cmd_timeout=None) -> list:
    """The safety_filter's --ros-args: the params file, and its folder as config_dir (rclpy does not tell a
    node its params file, so file names in it are resolved from there first), unless the file sets one;
    ``control_period`` (the nominal's wall period) and ``robot_cmd_timeout`` (the simulator's, the robot's
    command timeout the stale-state prediction models) unless the file sets them."""
    from ..config import load_yaml, node_parameters

    args = ["--params-file", str(params)]
    try:
        block = node_parameters(load_yaml(params), "safety_filter", str(params))
    except ValueError:        # the node reports a broken file itself
        block = {}
    if "config_dir" not in block:
        args += ["-p", f"config_dir:={params.resolve().parent}"]
    if control_period is not None and "control_period" not in block:
        args += ["-p", f"control_period:={float(control_period)!r}"]
    if robot_cmd_timeout is not None and "robot_cmd_timeout" not in block:
        args += ["-p", f"robot_cmd_timeout:={float(robot_cmd_timeout)!r}"]
    return args


def simulator_cmd_timeout(scenario: str, sim_params=None) -> float:
    """The command timeout [s] the simulator applies (0: it holds the last command), as nodes/simulator.py
    resolves its cmd_timeout / timeout_action parameters."""
    from ..nodes.simulator import CMD_TIMEOUTS, DEFAULT_CMD_TIMEOUT, DEFAULTS

    p = dict(DEFAULTS, **(sim_params or {}))
    if p["timeout_action"] == "hold":
        return 0.0
    timeout = float(p["cmd_timeout"])
    return CMD_TIMEOUTS.get(scenario, DEFAULT_CMD_TIMEOUT) if timeout < 0 else timeout


def _input_box(params: Path):
    """(input names, lower, upper) of the params file's model, for the plot; None if it cannot be built."""
    try:
        from ..config import load_yaml, node_parameters
        from ..models import make_model

        block = node_parameters(load_yaml(params), "safety_filter", str(params))
        model = make_model(block["model"], **(block.get("model_params") or {}))
        return list(model.input_names), np.asarray(model.u_min, float), np.asarray(model.u_max, float)
    except Exception:
        return None


def _diag_values(msg) -> dict:
    for st in msg.status:
        if "safety_filter" in st.name or "PL-CBF" in st.name:
            return given({kv.key: kv.value for kv in st.values}) | {"_level": st.level[0] if isinstance(st.level, bytes) else int(st.level)}
    return {}


class _Session:
    """One launch: the recorder node (in this process), the children and what the recorder saw."""

    TOPICS = ("/state", "/obstacles", "/friction", "/nominal_cmd", "/nominal_plan", "/nominal_path", "/cmd",
              "/diagnostics", "/safety_filter/selected_policy", "/simulator/clearance")

    def __init__(self, scenario, world, out: Path, params: Path, env: dict, seed: int, planner="ours"):
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMsg
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import Float64, Float64MultiArray, String

        from ..ros.recorder import Recorder

        self.scenario, self.world, self.out, self.params, self.env = scenario, world, out, params, env
        self.planner = planner
        self.sim_path = out / "sim_summary.json"
        self.traj, self.diags, self.selected = [], [], []
        self.procs = {}
        self.phase = "startup"
        self._flushed = time.monotonic()
        classes = (JointState, PointCloud2, Float64, Float64MultiArray, Float64MultiArray, PathMsg, Float64MultiArray,
                   DiagnosticArray, String, Float64)
        self.rec = Recorder(out / "run.mcap", dict(zip(self.TOPICS, classes)), on_message=self._on_message)
        try:       # what plcbf-replay needs to rebuild this filter (replay/offline.py)
            self.rec.bag.add_metadata(RUN_METADATA, run_metadata(scenario, params, seed))
        except Exception as exc:  # noqa: BLE001 - the node reports bad parameters itself
            self.rec.bag.add_metadata(RUN_METADATA, {"scenario": scenario, "params_file": str(params),
                                                     "error": f"parameters not recorded: {exc}"})

    def _on_message(self, topic, decode):
        if topic == "/state":
            x = np.asarray(decode().position, float)
            # Before the first command the simulator republishes its initial state every tick (time stands
            # still): keep one, so that traj[k] is the state at k dt.
            if not self.traj or self.rec.received["/cmd"] > 0 or not np.array_equal(x, self.traj[-1]):
                self.traj.append(x)
        elif topic == "/diagnostics":
            v = _diag_values(decode())
            if "cmd" in v:        # when it was answered: the simulated time of the newest state (the plot's x)
                v["_t"] = max(0, len(self.traj) - 1) * self.world.dt
            if "solve_time_ms" in v or "status_code" in v:
                self.diags.append(v)
        elif topic.endswith("selected_policy"):
            self.selected.append(decode().data)

    def sim_time(self):
        """Simulated time of the newest recorded state (None before the first one)."""
        return round((len(self.traj) - 1) * self.world.dt, 6) if self.traj else None

    def spin(self, timeout_s: float) -> None:
        """One turn: take what has arrived, then fail if a child the episode needs has exited."""
        import rclpy

        with signals_held():        # a signal waits until the bag's writes and flush are complete
            rclpy.spin_once(self.rec, timeout_sec=timeout_s)
            now = time.monotonic()
            if now - self._flushed >= FLUSH_PERIOD_S:     # a killed launcher leaves run.mcap readable (recover=True)
                self._flushed = now
                self.rec.bag.flush()
        check_nodes(self.procs, self.out, self.sim_path)

    def start(self, name, args) -> None:
        self.procs[name] = start_node(name, args, self.env, self.out)

    def wait_for(self, topic: str, name: str, what: str, limit_s: float, turn_s: float) -> None:
        ready_by = time.monotonic() + limit_s
        while self.rec.received[topic] == 0:
            self.spin(turn_s)
            if time.monotonic() > ready_by:
                raise not_ready(name, self.out, what, limit_s)

    def bring_up(self, steps_cap: int, seed: int, rate_factor: float, quiet: bool, sim_params=None) -> None:
        """The filter (ready once it reports status), then the simulator (once the recorder has its state),
        then the planner."""
        if not quiet:
            print("  starting safety_filter: imports, then the JIT compile of its filter step (a few to 20 s)")
        self.start("safety_filter", filter_args(self.params, self.world.dt / float(rate_factor),
                                                simulator_cmd_timeout(self.scenario, sim_params)))
        self.wait_for("/diagnostics", "safety_filter", "published no /diagnostics", 90.0, 0.1)
        # The simulator first: it publishes its initial state but only advances once commands flow, so
        # the recorder, once it has its state, records the episode from t = 0 (starting the planner
        # first let the loop run for a second before the recorder had matched the simulator).
        self.start("simulator", ["-p", f"scenario:={self.scenario}", "-p", f"max_steps:={steps_cap}",
                                 "-p", f"layout_seed:={int(seed)}", "-p", f"rate_factor:={float(rate_factor)}",
                                 "-p", f"summary_path:={self.sim_path}"]
                   + [a for k, v in (sim_params or {}).items() for a in ("-p", f"{k}:={v}")])
        self.wait_for("/state", "simulator", "published no state", 60.0, 0.05)
        if self.planner == "ours":
            self.start("nominal_planner", ["-p", f"scenario:={self.scenario}", "-p", f"layout_seed:={int(seed)}",
                                           "-p", "wait_for_subscribers:=2"])
        elif self.planner == "none":
            if not quiet:
                print(f"  no planner started: publish nominal_cmd (std_msgs/Float64MultiArray) in ROS domain "
                      f"{self.env['ROS_DOMAIN_ID']}; the simulator waits for the first command", flush=True)
        else:
            self.procs["planner"] = start_command("planner", self.planner, self.env, self.out)

    def episode(self, wall_limit: float, progress, quiet: bool, on_tick) -> None:
        """Until the simulator has written its summary (it exits a little later); any other exit of a
        child is a failure (check_nodes). Then drain what is in flight."""
        self.phase = "episode"
        t0, last_print, rx = time.monotonic(), -1.0, self.rec.received
        while not self.sim_path.exists():
            self.spin(0.05)
            if on_tick is not None:
                on_tick(self.procs, dict(rx), self.sim_time())
            now = time.monotonic() - t0
            if now > wall_limit:
                raise NodeFailure("plcbf-launch", f"episode did not finish within {wall_limit:.0f} s of wall time")
            if not quiet and now - last_print >= 1.0:
                last_print = now
                progress.show(progress_line(self.scenario, now, len(self.traj), rx["/cmd"],
                                            next((d for d in reversed(self.diags) if "cmd" in d), None)))
        # The last state's nominal and its answer: at least 0.1 s, at most 0.25 s (a longer wait lets the
        # filter's nominal_timeout expire before it is stopped).
        self.phase = "drain"
        start = time.monotonic()
        while time.monotonic() - start < 0.25 and (time.monotonic() - start < 0.1 or rx["/cmd"] < rx["/nominal_cmd"]):
            self.spin(0.02)

    def close(self) -> dict:
        """Stop the children, take the last messages, close the bag. Returns the exit codes."""
        import rclpy

        codes = stop_nodes(self.procs) if self.procs else {}
        for _ in range(10):
            rclpy.spin_once(self.rec, timeout_sec=0.02)
        self.rec.close()
        self.rec.destroy_node()
        return codes


def run(scenario: str, out: Path, duration: float, params_file=None, *, rate_factor: float = 1.0,
        max_steps=None, domain_id=None, quiet=False, seed: int = -1, on_tick=None,
        sim_params=None, planner="ours") -> dict:
    """Run one episode over ROS; returns the summary dict (also written to out/summary.json).

    ``on_tick(procs, received, sim_time_s)``, if given, is called on every turn of the episode loop (all
    three children started) with the children ({name: (Popen, log)}), the recorder's message counts per
    topic and the simulated time of the newest state (None before the first): a hook for tests and
    supervisors. ``sim_params``: extra simulator parameters {name: value} (e.g. cmd_timeout, timeout_action).
    ``planner``: "ours" (nominal_planner), "none", or a user's program as an argv list.
    """
    if not (planner in ("ours", "none") or (isinstance(planner, (list, tuple)) and planner)):
        raise ValueError(f"planner: 'ours', 'none' or a non-empty argv list, got {planner!r}")
    if planner not in ("ours", "none") and shutil.which(planner[0]) is None:
        raise ValueError(f"planner: no such program: {planner[0]}")
    from ..config import resolve_path
    from ..scenarios import get_scenario

    sc = get_scenario(scenario)
    out.mkdir(parents=True, exist_ok=True)
    (out / "sim_summary.json").unlink(missing_ok=True)          # a previous run's summary must not end this one
    params = resolve_path(params_file or sc.filter_config, key="--params")
    env = isolated_env(domain_id)
    os.environ.update({k: env[k] for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")})
    if not quiet:
        for line in join_lines(int(env["ROS_DOMAIN_ID"])):
            print(line, flush=True)
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    world = sc.world(seed)
    steps_cap = int(max_steps if max_steps is not None else round(duration / world.dt))
    # rclpy's own handlers would shut the context down on SIGINT/SIGTERM, and the recorder could then
    # neither drain nor close the bag: the launcher handles both signals itself (signals_interrupt).
    rclpy.init(signal_handler_options=SignalHandlerOptions.NO)
    progress = Progress()
    interrupted_by = failure = None
    t_start = time.monotonic()
    with signals_interrupt() as (disarm, signals_seen):
        session = None
        try:
            try:
                session = _Session(scenario, world, out, params, env, seed, planner)
                session.bring_up(steps_cap, seed, rate_factor, quiet, sim_params or {})
                session.episode(60.0 + 2.0 * duration / rate_factor, progress, quiet, on_tick)
            finally:
                disarm()     # from here on a signal is noted, not raised: the clean-up runs to its end
        except (Interrupted, KeyboardInterrupt) as exc:
            interrupted_by = str(exc) if isinstance(exc, Interrupted) else "SIGINT"
        except NodeFailure as exc:
            failure = exc.record()
        except Exception as exc:  # noqa: BLE001 - the summary and the bag must still be written
            traceback.print_exc()
            failure = NodeFailure("plcbf-launch", f"launcher error: {exc!r}").record()
        finally:
            progress.end()
            codes = session.close() if session is not None else {}
            rclpy.try_shutdown()
        if session is None:
            raise RuntimeError(f"plcbf-launch: the recorder could not start: {failure}")
        if failure is not None:
            failure.update(phase=session.phase, episode_time_s=session.sim_time(),
                           commands_answered=int(session.rec.received["/cmd"]))
            print(f"  error: {failure['message']}", file=sys.stderr)
        summary = _summary(session, codes, interrupted_by or (signals_seen[0] if signals_seen else None), failure,
                           time.monotonic() - t_start)
        (out / "summary.json").write_text(json.dumps(summary, indent=2))
        _plot(session, summary)
    return summary


def _read_sim_summary(path: Path) -> dict:
    """The simulator's summary; {} if it wrote none, {'error': ...} if it is unreadable (killed mid-write)."""
    if not path.exists():
        return {}
    try:
        return json.loads(path.read_text())
    except ValueError as exc:
        return {"error": f"{path.name} unreadable: {exc}"}


def _summary(session: _Session, codes: dict, interrupted_by, failure, wall_s: float) -> dict:
    rec, diags, traj, out = session.rec, session.diags, session.traj, session.out
    sim = _read_sim_summary(session.sim_path)
    if "error" in sim and failure is None:
        failure = {"process": "simulator", "exit_code": codes.get("simulator"), "signal": None,
                   "message": sim["error"], "log": str(out / "simulator.log"), "phase": session.phase,
                   "episode_time_s": session.sim_time(), "commands_answered": int(rec.received["/cmd"])}
    received = dict(rec.received)
    accounting = command_accounting(received.get("/nominal_cmd", 0), received.get("/cmd", 0),
                                    rec.startup_unanswered, diags)
    solve = [float(d["solve_time_ms"]) for d in diags if "solve_time_ms" in d]
    commands = [d for d in diags if "cmd" in d]
    node_lat = [float(d["node_latency_ms"]) for d in diags if d.get("node_latency_ms", "n/a") != "n/a"]
    dropped = [int(d["obstacles_dropped"]) for d in diags if "obstacles_dropped" in d]
    e2e = list(rec.e2e_ms)
    timing = deadline_summary(diags)
    return {
        "scenario": session.scenario,
        "ros_domain_id": int(session.env["ROS_DOMAIN_ID"]),
        "planner": planner_name(session.planner),
        # without the simulator's summary (it died) whether it collided is unknown: None
        "collided": bool(sim["collided"]) if "collided" in sim else None,
        "min_clearance_m": sim.get("min_clearance_m"),
        "goal_reached": sim.get("goal_reached") if hasattr(session.world, "goal") else None,    # None: no goal
        "goal_tolerance_m": getattr(session.world, "goal_tolerance", None),   # reached: closer than this
        "steps": int(sim["steps"]) if "steps" in sim else max(0, len(traj) - 1),       # else: the states recorded
        "commands": len(commands),
        "interventions": int(sum(d.get("intervening") == "True" for d in commands)),
        "filter_ms_p50": float(np.percentile(solve[1:], 50)) if len(solve) > 1 else None,
        "filter_ms_p99": float(np.percentile(solve[1:], 99)) if len(solve) > 1 else None,
        "node_latency_ms_p50": float(np.percentile(node_lat[1:], 50)) if len(node_lat) > 1 else None,
        "node_latency_ms_p99": float(np.percentile(node_lat[1:], 99)) if len(node_lat) > 1 else None,
        "e2e_ms_p50": float(np.percentile(e2e, 50)) if e2e else None,
        "e2e_ms_p99": float(np.percentile(e2e, 99)) if e2e else None,
        "missed_commands": accounting["missed_commands"],
        **timing,
        "cmd_timeouts": sim.get("cmd_timeouts"),
        "brake_steps_without_cmd": sim.get("brake_steps_without_cmd"),
        "nominals_dropped": accounting["nominals_dropped"],
        "timer_commands": accounting["timer_commands"],
        "startup_unanswered_nominals": int(rec.startup_unanswered),
        "status_codes_seen": sorted({int(d["status_code"]) for d in diags if "status_code" in d}),
        "status_counts": status_counts(diags),
        "obstacles_dropped_max": max(dropped) if dropped else 0,
        "messages_received": received,
        "messages_written": rec.written,
        "recorder_errors": list(rec.errors),
        "exit_codes": codes,
        "pids": {n: p.pid for n, (p, _) in session.procs.items()},
        "interrupted": interrupted_by is not None,
        "interrupted_by": interrupted_by,
        "failure": failure,
        "error": None if failure is None else failure["message"],
        "wall_s": round(wall_s, 2),
        "bag": str(out / "run.mcap"),
    }


def _plot(session: _Session, summary: dict) -> None:
    """run.png beside the summary (and its path into it); a plot failure must not lose the run."""
    out, world = session.out, session.world
    try:
        from .run_plot import plot_run

        states = np.array(session.traj) if session.traj else np.zeros((0, len(world.state_names)))
        clearance = [world.clearance(x, k * world.dt) for k, x in enumerate(states)]     # the true one
        f = summary["failure"]
        note = (f"run FAILED: {f['message'].split('; see ')[0]} (episode time {f.get('episode_time_s')} s)" if f
                else f"run interrupted by {summary['interrupted_by']}" if summary["interrupted"] else None)
        plot_run(out / "run.png", world, states, session.diags, session.selected, steps=summary["steps"],
                 clearance=clearance, input_box=_input_box(session.params), note=note,
                 min_clearance=summary.get("min_clearance_m"),
                 stalls=summary.get("stalls") or [], misses=summary.get("deadline_miss_times_s") or [])
        summary["plot"] = str(out / "run.png")
    except Exception as exc:  # noqa: BLE001
        summary["plot_error"] = repr(exc)
    (out / "summary.json").write_text(json.dumps(summary, indent=2))


def planner_name(planner) -> str:
    """summary.json's ``planner``: 'nominal_planner', 'none' or the user's command line."""
    if planner == "ours":
        return "nominal_planner"
    return planner if planner == "none" else shlex.join(planner)


def exit_status(summary: dict) -> int:
    """plcbf-launch's exit status for a run's summary (the module docstring lists them)."""
    if summary.get("interrupted"):
        name = summary.get("interrupted_by") or "SIGINT"
        return 128 + int(getattr(signal, name, signal.SIGINT))
    if summary.get("failure") is not None:
        return EXIT_FAILED
    return EXIT_COLLIDED if summary.get("collided") else EXIT_OK


def main(argv=None) -> int:
    from ..scenarios import scenario_names

    ap = argparse.ArgumentParser(prog="plcbf-launch", description=__doc__.splitlines()[0],
                                 epilog="exit status: 0 safe episode, 1 collision, 3 a node failed (summary.json: "
                                        "failure), 130/143 interrupted by SIGINT/SIGTERM")
    ap.add_argument("scenario", choices=scenario_names())
    ap.add_argument("--duration", type=float, default=40.0, help="episode length in simulated seconds")
    ap.add_argument("--out", type=Path, default=None, help="output directory (default out/<scenario>-<time>)")
    ap.add_argument("--params", default=None, help="safety_filter parameters file (default config/<scenario>.yaml)")
    ap.add_argument("--rate-factor", type=float, default=1.0, help="simulated seconds per wall second")
    ap.add_argument("--seed", type=int, default=-1,
                    help="random obstacle layout (highway, quadrotor); -1: the default layout")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: derived from the pid)")
    who = ap.add_mutually_exclusive_group()
    who.add_argument("--planner", metavar="CMD", default=None,
                     help="run this program as the planner instead of ours (split like a shell command line, "
                          "e.g. --planner 'python3 my_planner.py'); it runs in the run's ROS domain, output in "
                          "DIR/planner.log")
    who.add_argument("--no-planner", action="store_true",
                     help="start no planner: run yours in the printed ROS domain (--domain-id fixes it)")
    args = ap.parse_args(argv)
    planner = "none" if args.no_planner else shlex.split(args.planner) if args.planner else "ours"
    if planner == []:
        ap.error("--planner: an empty command")
    if planner not in ("ours", "none") and shutil.which(planner[0]) is None:
        ap.error(f"--planner: no such program: {planner[0]}")
    out = args.out or Path("out") / f"{args.scenario}-{time.strftime('%Y%m%d-%H%M%S')}"
    print(f"plcbf-launch {args.scenario}: simulator + {planner_name(planner)} + safety_filter, outputs in {out}")
    try:
        s = run(args.scenario, out, args.duration, args.params, rate_factor=args.rate_factor,
                domain_id=args.domain_id, seed=args.seed, planner=planner)
    except RuntimeError as exc:
        print(f"plcbf-launch: {exc}", file=sys.stderr)
        return EXIT_FAILED
    for line in summary_lines(s):
        print(line)
    print(f"  outputs: {out}/summary.json, {out}/run.mcap, {out}/run.png (node logs: {out}/*.log)")
    return exit_status(s)


if __name__ == "__main__":
    sys.exit(main())
