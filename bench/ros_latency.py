"""ROS transport + filter latency: a bare relay vs the safety_filter node, in the same run.

    .venv/bin/python bench/ros_latency.py [--count 2000] [--rate 100]

This process publishes `count` nominal commands at `rate` Hz (plus a fixed state far from the
obstacle and an empty obstacle cloud at 20 Hz) and receives `cmd` back, from (a) the
`command_relay` node and (b) the `safety_filter` node (double-integrator config), each a separate
process on an isolated DDS domain. The nominal is safe there, so the filter returns it unchanged
(zero intervention) and every reply is matched to its command by value; the filter's solve times
come from its /diagnostics, recorded by a separate collector process (the same collector runs for
the relay run, so both runs carry the same extra process). Per command:
  e2e = reply received - nominal published (perf_counter in this process),
  overhead = e2e - the filter's own solve time (from its /diagnostics).
Ends with one JSON line.
"""
from __future__ import annotations

import argparse
import json
import os
import subprocess
import sys
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(ROOT))


def collect_diagnostics(domain: int, outfile: str) -> int:
    """Child process: record solve_time_ms per nominal from /diagnostics until SIGINT, then write JSON.

    Kept out of the timing process so that parsing 100 diagnostics/s does not compete with the
    reception of the filtered commands (which would bias the filter's e2e against the relay's).
    """
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from plcbf_ros.nodes.common import qos_by_name

    rclpy.init()
    node = rclpy.create_node("latency_bench_diagnostics")
    solve = {}

    def on_diag(msg):
        for st in msg.status:
            vals = {kv.key: kv.value for kv in st.values}
            if "solve_time_ms" in vals and "nominal" in vals:
                solve[vals["nominal"]] = float(vals["solve_time_ms"])

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos_by_name("reliable", "qos", depth=200))
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        with open(outfile, "w") as fh:
            json.dump(solve, fh)
        rclpy.try_shutdown()
    return 0


def run_target(module: str, args: list, count: int, rate: float, domain: int, warmup: int = 50) -> dict:
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.ros import conversions as conv
    from plcbf_ros.nodes.common import qos_by_name

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log = open(os.path.join(os.environ.get("PLCBF_BENCH_LOG_DIR", "/tmp"), f"ros_latency_{domain}.log"), "w")
    proc = subprocess.Popen([sys.executable, "-m", module, "--ros-args", *args], env=env,
                            stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    import signal
    import tempfile

    diag_file = tempfile.NamedTemporaryFile(suffix=".json", delete=False).name
    collector = subprocess.Popen([sys.executable, __file__, "--collect-diag", str(domain), diag_file], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node("latency_bench")
    q = qos_by_name("reliable", "qos", depth=100)
    pub_nom = node.create_publisher(Float64MultiArray, "nominal_cmd", q)
    pub_state = node.create_publisher(JointState, "state", q)
    pub_obs = node.create_publisher(PointCloud2, "obstacles", q)
    sent, got, solve = {}, {}, {}
    lock = threading.Lock()

    def key(values):
        return tuple(round(float(v), 12) for v in values)

    def on_cmd(msg):
        t = time.perf_counter()
        with lock:
            got.setdefault(key(msg.data), t)

    node.create_subscription(Float64MultiArray, "cmd", on_cmd, q)
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    spinner = threading.Thread(target=ex.spin, daemon=True)
    spinner.start()
    x = np.array([-20.0, 5.0, 0.0, 0.0])

    def publish_world():
        stamp = node.get_clock().now().to_msg()
        pub_state.publish(conv.joint_state_from_state(x, ("px", "py", "vx", "vy"), stamp))
        pub_obs.publish(conv.obstacles_to_cloud(np.array([[0, 0, 0, 0, 0, 0, 1.0]]), "map", stamp))

    # Wait until the target answers (JIT warm-up, discovery).
    deadline = time.monotonic() + 120
    probe = 0
    while True:
        publish_world()
        u = np.array([1e-3, -1e-3 * (probe + 1)])
        pub_nom.publish(conv.command_to_msg(u))
        time.sleep(0.05)
        with lock:
            if key(u) in got or len(got) > 0:
                break
        probe += 1
        if time.monotonic() > deadline or proc.poll() is not None:
            raise SystemExit(f"{module} did not answer")
    with lock:
        got.clear()
    period = 1.0 / rate
    t_next = time.perf_counter()
    last_world = 0.0
    for k in range(count + warmup):
        if k % 100 == 0 and proc.poll() is not None:
            raise SystemExit(f"{module} exited with code {proc.returncode} during the run (see its log)")
        if time.perf_counter() - last_world > 0.05:
            publish_world()
            last_world = time.perf_counter()
        u = np.array([0.1 + 1e-6 * k, -0.05 - 1e-6 * k])
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)    # sleeping releases the GIL for the receiving thread (no busy wait)
        t_pub = time.perf_counter()
        pub_nom.publish(conv.command_to_msg(u))
        if k >= warmup:
            sent[key(u)] = t_pub
        t_next += period
    time.sleep(0.5)
    ex.shutdown(timeout_sec=5.0)
    node.destroy_node()
    rclpy.try_shutdown()
    proc.terminate()
    try:
        proc.wait(10)
    except subprocess.TimeoutExpired:
        proc.kill()
    collector.send_signal(signal.SIGINT)
    try:
        collector.wait(20)
        with open(diag_file) as fh:
            raw = json.load(fh)
        solve = {key(float(v) for v in k.split(",")): ms for k, ms in raw.items()}
    except (subprocess.TimeoutExpired, OSError, ValueError):
        collector.kill()
    os.unlink(diag_file)
    with lock:
        e2e = np.array([(got[k] - t) * 1e3 for k, t in sent.items() if k in got])
        over = np.array([(got[k] - t) * 1e3 - solve[k] for k, t in sent.items() if k in got and k in solve])
        sv = np.array([solve[k] for k in sent if k in solve])
    return {"e2e": e2e, "overhead": over, "solve": sv, "missed": len(sent) - len(e2e)}


def _pct(a, q):
    return round(float(np.percentile(a, q)), 4) if len(a) else None


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2000, help="nominal commands per target, over all rounds")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--rounds", type=int, default=4,
                    help="alternate relay and filter runs this many times (count / rounds commands each) and pool "
                         "the samples, so slow drifts of a shared VM hit both targets alike")
    ap.add_argument("--filter-args", default="", help="extra --ros-args for the filter, e.g. '-p executor:=single'")
    ap.add_argument("--relay-args", default="", help="extra --ros-args for the relay, e.g. '-p executor:=lean'")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority for BOTH nodes (their realtime_priority parameter; 0 = normal scheduling)")
    args = ap.parse_args(argv)
    rt = ["-p", f"realtime_priority:={args.realtime_priority}"]
    base = 100 + os.getpid() % 100
    per_round = max(1, args.count // max(1, args.rounds))
    targets = (("relay", "plcbf_ros.nodes.relay", [*rt, *args.relay_args.split()]),
               ("filter", "plcbf_ros.nodes.safety_filter",
                ["--params-file", str(ROOT / "config" / "double_integrator.yaml"),
                 "-p", "nominal_timeout:=0.0", "-p", "rollout_marker_period:=1000.0", *rt,
                 *args.filter_args.split()]))
    pooled = {name: {"e2e": [], "overhead": [], "solve": [], "missed": 0} for name, _, _ in targets}
    rounds = []
    run = 0
    # Each target in its own interpreter: rclpy cannot be re-initialised on another domain cleanly.
    for _ in range(max(1, args.rounds)):
        this = {}
        for name, module, extra in targets:
            out = subprocess.run([sys.executable, __file__, "--child", name, module, str(base + run),
                                  str(per_round), str(args.rate), json.dumps(extra)],
                                 capture_output=True, text=True, timeout=300)
            run += 1
            if out.returncode != 0:
                print(out.stdout, out.stderr, file=sys.stderr)
                return 1
            r = json.loads(out.stdout.strip().splitlines()[-1])
            for k in ("e2e", "overhead", "solve"):
                pooled[name][k].extend(r[k])
            pooled[name]["missed"] += r["missed"]
            this[name] = r
        rp99 = _pct(this["relay"]["e2e"], 99)
        rounds.append(round(_pct(this["filter"]["overhead"], 99) / rp99, 3) if rp99 else None)
    r, f = pooled["relay"], pooled["filter"]
    relay_p99 = _pct(r["e2e"], 99)
    res = {
        "count": per_round * max(1, args.rounds), "rate_hz": args.rate, "rounds": max(1, args.rounds),
        "p50_ms": _pct(f["e2e"], 50), "p99_ms": _pct(f["e2e"], 99), "filter_p50_ms": _pct(f["solve"], 50),
        "filter_p99_ms": _pct(f["solve"], 99), "overhead_p50_ms": _pct(f["overhead"], 50),
        "overhead_p99_ms": _pct(f["overhead"], 99), "relay_p50_ms": _pct(r["e2e"], 50), "relay_p99_ms": relay_p99,
        "overhead_ratio": round(_pct(f["overhead"], 99) / relay_p99, 3) if relay_p99 else None,
        "overhead_ratio_per_round": rounds,
        "missed": f["missed"], "relay_missed": r["missed"],
        "filter_args": args.filter_args, "relay_args": args.relay_args, "realtime_priority": args.realtime_priority,
    }
    print(f"relay: p50 {res['relay_p50_ms']} ms p99 {relay_p99} ms | filter node: e2e p50 {res['p50_ms']} ms "
          f"p99 {res['p99_ms']} ms, compute p50 {res['filter_p50_ms']} ms, overhead p50 {res['overhead_p50_ms']} "
          f"p99 {res['overhead_p99_ms']} ms (ratio {res['overhead_ratio']}; per round {rounds}), missed {f['missed']}")
    print(json.dumps(res))
    return 0


def child(argv) -> int:
    name, module, domain, count, rate, extra = argv
    r = run_target(module, json.loads(extra), int(count), float(rate), int(domain))
    print(json.dumps({"name": name, "e2e": [round(float(v), 5) for v in r["e2e"]],
                      "overhead": [round(float(v), 5) for v in (r["overhead"] if len(r["overhead"]) else r["e2e"])],
                      "solve": [round(float(v), 5) for v in r["solve"]], "missed": r["missed"]}))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--child":
        sys.exit(child(sys.argv[2:]))
    if len(sys.argv) > 1 and sys.argv[1] == "--collect-diag":
        sys.exit(collect_diagnostics(int(sys.argv[2]), sys.argv[3]))
    sys.exit(main())
