"""Soak test: memory, latency drift and recompilation over a long run.

    .venv/bin/python test/stress/soak.py --core-steps 1000000            # the core filter step, changing obstacles
    .venv/bin/python test/stress/soak.py --core-steps 0 --ros-minutes 10 # the node over ROS at 100 Hz

As tests: ``pytest -m stress test/stress/test_soak.py`` (both sizes above); a 3000-step core soak is part
of the default suite.

Core: SafetyFilter.step (double integrator by default, ``--params``) on a random walk of states with an
obstacle set that changes every step (0 .. max_obstacles obstacles at random places). Every
``--window`` steps it prints the RSS, p50/p99 step time of the window and the jit cache size; at the
end: RSS growth after warm-up (must stay within 2 %), p99 drift (last window / first window) and
whether the compiled step was recompiled after warm-up (cache size unchanged).

ROS: the safety_filter node in-process with a driver node (one executor, this process) publishing
state, obstacles (changing) and nominal commands at ``--rate`` Hz for ``--ros-minutes``: prints per
minute the commands sent / answered, p99 of the node's own latency (from /diagnostics) and the RSS;
at the end missed commands (must be 0 at rates the node sustains; counted from the node's first answer,
nominals lost during DDS discovery are reported as startup_unanswered) and the RSS growth.
"""
from __future__ import annotations

import argparse
import json
import resource
import time
from pathlib import Path

import numpy as np

from plcbf_ros.precision import configure_cpu_runtime, enable_x64

REPO = Path(__file__).resolve().parents[2]


def rss_mb() -> float:
    """Current resident set size [MB] (from /proc; ru_maxrss is the peak)."""
    try:
        for line in Path("/proc/self/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return float(line.split()[1]) / 1024.0
    except OSError:
        pass
    return resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024.0


def random_obstacles(rng, cap: int) -> np.ndarray:
    k = int(rng.integers(0, cap + 1))
    obs = np.zeros((k, 7))
    obs[:, 0:2] = rng.uniform(-8, 8, (k, 2))
    obs[:, 3:5] = rng.normal(0, 0.5, (k, 2))
    obs[:, 6] = rng.uniform(0.3, 1.5, k)
    return obs


def core_soak(params: str, steps: int, window: int, warmup: int, seed: int) -> dict:
    from plcbf_ros.config import load_filter
    from plcbf_ros.core.snapshot import make_snapshot

    filt = load_filter(params)
    rng = np.random.default_rng(seed)
    n, cap = filt.spec.model.n, filt.spec.max_obstacles
    x = np.zeros(n)
    ms = np.empty(window)
    rows, cache0, rss0 = [], None, None
    for k in range(steps):
        x = np.clip(x + rng.normal(0, 0.05, n), -8, 8)
        snap = make_snapshot(random_obstacles(rng, cap), 1.0, cap, reference_position=x[:2])
        t = time.perf_counter()
        filt.step(x, snap, rng.uniform(filt.params.u_min, filt.params.u_max))
        ms[k % window] = (time.perf_counter() - t) * 1e3
        if k + 1 == warmup:
            cache0, rss0 = filt._pure._cache_size(), rss_mb()
        if (k + 1) % window == 0:
            row = {"steps": k + 1, "rss_mb": round(rss_mb(), 1), "p50_ms": round(float(np.percentile(ms, 50)), 4),
                   "p99_ms": round(float(np.percentile(ms, 99)), 4), "jit_cache": filt._pure._cache_size()}
            rows.append(row)
            print(json.dumps(row), flush=True)
    if not rows:
        raise ValueError("--core-steps must be at least --window")
    rss0 = rss0 if rss0 is not None else rows[0]["rss_mb"]
    out = {"core_steps": steps, "rss_growth_pct": round(100.0 * (rows[-1]["rss_mb"] - rss0) / rss0, 2),
           "p99_drift": round(rows[-1]["p99_ms"] / rows[0]["p99_ms"], 3),
           "recompiled_after_warmup": cache0 is not None and rows[-1]["jit_cache"] != cache0}
    print("core:", json.dumps(out), flush=True)
    return out


def ros_soak(params: str, minutes: float, rate: float, seed: int) -> dict:
    import os

    os.environ.setdefault("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
    os.environ.setdefault("ROS_DOMAIN_ID", str(150 + os.getpid() % 50))
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.ros import conversions as conv

    rclpy.init()
    node = SafetyFilterNode(parameter_overrides=overrides_from_file(params, "safety_filter"))
    drv = rclpy.create_node("soak_driver")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    ex.add_node(drv)
    names = list(node.filter.spec.model.state_names)
    n, cap = len(names), node.filter.spec.max_obstacles
    pub_s = drv.create_publisher(JointState, "state", 10)
    pub_o = drv.create_publisher(PointCloud2, "obstacles", 10)
    pub_n = drv.create_publisher(Float64MultiArray, "nominal_cmd", 10)
    stats = {"sent": 0, "answered": 0, "lat": [], "dropped": 0}
    drv.create_subscription(Float64MultiArray, "cmd", lambda msg: stats.__setitem__("answered", stats["answered"] + 1),
                            100)

    def on_diag(msg):
        for st in msg.status:
            for kv in st.values:
                if kv.key == "node_latency_ms" and kv.value != "n/a":
                    stats["lat"].append(float(kv.value))
                elif kv.key == "nominal_dropped":          # cumulative: skipped for a newer nominal (overload)
                    stats["dropped"] = max(stats["dropped"], int(kv.value))

    drv.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 100)
    rng = np.random.default_rng(seed)
    x = np.zeros(n)

    def tick():
        nonlocal x
        x = np.clip(x + rng.normal(0, 0.02, n), -8, 8)
        pub_s.publish(conv.joint_state_from_state(x, names, drv.get_clock().now().to_msg()))
        pub_o.publish(conv.obstacles_to_cloud(random_obstacles(rng, cap), "map", None))
        pub_n.publish(conv.command_to_msg(rng.uniform(node.filter.params.u_min, node.filter.params.u_max)))
        stats["sent"] += 1

    deadline = time.monotonic() + 10.0
    while not (pub_n.get_subscription_count() and node.pub_cmd.get_subscription_count()):
        ex.spin_once(timeout_sec=0.05)
        if time.monotonic() > deadline:
            raise RuntimeError("ros: discovery timed out")
    # Matched publishers are not yet matched readers: a nominal sent in the first instants of discovery can
    # be lost on the wire (volatile). Probe until the node answers, let the probes settle with nothing in
    # flight, then start the timer: the soak measures the node, not DDS discovery (as plcbf-launch's
    # startup_unanswered).
    deadline = time.monotonic() + 30.0
    while stats["answered"] == 0:
        tick()
        settle = time.monotonic() + 0.05
        while time.monotonic() < settle:
            ex.spin_once(timeout_sec=0.005)
        if time.monotonic() > deadline:
            raise RuntimeError("ros: no answer within 30 s")
    settle = time.monotonic() + 0.5
    while time.monotonic() < settle:
        ex.spin_once(timeout_sec=0.005)
    startup_unanswered = stats["sent"] - stats["answered"]
    stats["sent"] = stats["answered"] = 0
    timer = drv.create_timer(1.0 / rate, tick)
    rss_start, rows = rss_mb(), []
    t_end = time.monotonic() + 60.0 * minutes
    minute_end = time.monotonic() + 60.0
    sent0 = ans0 = 0
    while time.monotonic() < t_end:
        ex.spin_once(timeout_sec=0.005)
        if time.monotonic() >= minute_end or time.monotonic() >= t_end:
            lat = np.asarray(stats["lat"]) if stats["lat"] else np.zeros(1)
            row = {"minute": len(rows) + 1, "sent": stats["sent"] - sent0, "answered": stats["answered"] - ans0,
                   "latency_p99_ms": round(float(np.percentile(lat, 99)), 3), "rss_mb": round(rss_mb(), 1)}
            rows.append(row)
            print(json.dumps(row), flush=True)
            sent0, ans0, stats["lat"] = stats["sent"], stats["answered"], []
            minute_end += 60.0
    timer.cancel()                           # nothing more is sent; then the last answers arrive
    for _ in range(50):
        ex.spin_once(timeout_sec=0.01)
    out = {"ros_minutes": minutes, "rate_hz": rate, "sent": stats["sent"], "answered": stats["answered"],
           "dropped": stats["dropped"], "missed": stats["sent"] - stats["answered"] - stats["dropped"],
           "startup_unanswered": startup_unanswered,
           "rss_growth_pct": round(100.0 * (rows[-1]["rss_mb"] - rss_start) / rss_start, 2) if rows else 0.0}
    print("ros:", json.dumps(out), flush=True)
    ex.shutdown(timeout_sec=1.0)
    node.destroy_node()
    drv.destroy_node()
    rclpy.try_shutdown()
    return out


RSS_GROWTH_PCT = 2.0     # the most the resident set may grow after warm-up (either soak)


def core_failures(res: dict) -> list:
    """Why a core soak failed (empty: it passed): RSS growth after warm-up, a recompiled step."""
    out = []
    if abs(res["rss_growth_pct"]) > RSS_GROWTH_PCT:
        out.append(f"core: RSS grew {res['rss_growth_pct']} % after warm-up (limit {RSS_GROWTH_PCT} %)")
    if res["recompiled_after_warmup"]:
        out.append("core: the step was recompiled after warm-up")
    return out


def ros_failures(res: dict) -> list:
    """Why a ROS soak failed (empty: it passed): missed commands, RSS growth."""
    out = []
    if res["missed"]:
        out.append(f"ros: {res['missed']} nominal(s) neither answered nor dropped for a newer one")
    if abs(res["rss_growth_pct"]) > RSS_GROWTH_PCT:
        out.append(f"ros: RSS grew {res['rss_growth_pct']} % (limit {RSS_GROWTH_PCT} %)")
    return out


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--params", default=str(REPO / "config" / "double_integrator.yaml"))
    ap.add_argument("--core-steps", type=int, default=1_000_000, help="core filter steps (0: skip; default 1e6)")
    ap.add_argument("--window", type=int, default=50_000, help="steps per report line (default 50000)")
    ap.add_argument("--warmup", type=int, default=10_000, help="steps before the RSS / jit-cache baseline")
    ap.add_argument("--ros-minutes", type=float, default=0.0, help="minutes of the ROS soak (0: skip)")
    ap.add_argument("--rate", type=float, default=100.0, help="ROS soak command rate [Hz] (default 100)")
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    configure_cpu_runtime()
    enable_x64()
    failed = []
    if args.core_steps:
        failed += core_failures(core_soak(args.params, args.core_steps, min(args.window, args.core_steps),
                                          min(args.warmup, args.core_steps), args.seed))
    if args.ros_minutes > 0:
        failed += ros_failures(ros_soak(args.params, args.ros_minutes, args.rate, args.seed))
    print("FAIL: " + "; ".join(failed) if failed else "PASS", flush=True)
    return 1 if failed else 0


if __name__ == "__main__":
    raise SystemExit(main())
