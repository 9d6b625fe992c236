"""Overload: the safety filter node under a flood of nominal commands (`bench/ros_latency.py --flood`).

    .venv/bin/python bench/ros_latency.py --flood [--scenarios double_integrator,highway,quadrotor]
                                          [--flood-rates 50,100,200,400,800,1600] [--flood-seconds 4]

For each scenario one filter node (the scenario's config, ``mode: shadow`` so that cmd carries the
nominal and every answer names the nominal it answers, while the filter step still runs in full) gets
its world (the scenario's initial state, visible obstacles and friction, republished at 20 Hz) and
nominal commands at each rate in turn for a few seconds. Per rate:

  sent        nominals published by this process
  answered    commands received (each matched by value to its nominal)
  dropped     the node's own count of nominals it skipped for a newer one (diagnostics nominal_dropped)
  lost        sent - (answered + dropped): never reached the node's callback (its subscription queue
              overflowed) or unanswered; 0 expected (under 'newest' the queue holds 1000)
  out_of_order answers to an older nominal after a newer one was answered (must be 0)
  e2e p50/p99 of the answered commands (nominal published -> cmd received, this process's clock)
  answer_hz   answered / duration

The sustainable rate of a scenario is the highest rate at which >= 99 % of the nominals were answered.
Ends with one JSON line.
"""
from __future__ import annotations

import json
import os
import signal
import subprocess
import sys
import tempfile
import threading
import time
from pathlib import Path

import numpy as np

ROOT = Path(__file__).resolve().parents[1]

WORLD_PERIOD_S = 0.05
SUSTAINED = 0.99


def _pct(a, q):
    return round(float(np.percentile(a, q)), 3) if len(a) else None


class FloodTarget:
    """One filter process and this process's endpoints for it."""

    def __init__(self, scenario: str, node, env: dict, log_dir: str):
        from diagnostic_msgs.msg import DiagnosticArray
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import Float64, Float64MultiArray

        from plcbf_ros.launch.cli import filter_args
        from plcbf_ros.nodes.common import qos_by_name
        from plcbf_ros.scenarios import get_scenario

        sc = get_scenario(scenario)
        self.world = sc.world(0)
        self.scenario, self.ns = scenario, f"/flood_{scenario}"
        self.log = open(os.path.join(log_dir, f"ros_flood_{scenario}.log"), "w")
        params = ROOT / "config" / sc.filter_config
        args = [*filter_args(params), "-r", f"__ns:={self.ns}", "-p", "mode:=shadow", "-p", "nominal_timeout:=0.0",
                "-p", "state_timeout:=0.0", "-p", "obstacles_timeout:=0.0", "-p", "friction_timeout:=0.0",
                "-p", "rollout_marker_period:=1000.0"]
        self.proc = subprocess.Popen([sys.executable, "-m", "plcbf_ros.nodes.safety_filter", "--ros-args", *args],
                                     env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        qos = qos_by_name("reliable", "qos", depth=100)
        self.pub_nom = node.create_publisher(Float64MultiArray, f"{self.ns}/nominal_cmd", qos)
        self.pub_state = node.create_publisher(JointState, f"{self.ns}/state", 10)
        self.pub_obs = node.create_publisher(PointCloud2, f"{self.ns}/obstacles", 10)
        self.pub_fric = node.create_publisher(Float64, f"{self.ns}/friction", 10)
        self.got = []                      # (first input value, receive time) per cmd, in arrival order
        self.lock = threading.Lock()
        self.last_diag = None              # raw bytes of the newest diagnostics of this node
        self.m = len(self.world.input_names)
        node.create_subscription(Float64MultiArray, f"{self.ns}/cmd", self._on_cmd, qos)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, qos, raw=True)
        self._float64 = Float64
        self._conv_world = (np.asarray(self.world.x0, float), self.world.visible_obstacles(self.world.x0, 0.0),
                            float(self.world.friction(self.world.x0)))

    def _on_cmd(self, msg):
        t = time.perf_counter()
        with self.lock:
            self.got.append((float(msg.data[0]), t))

    def _on_diag(self, raw):
        if self.ns.encode() in raw and b"nominal_dropped_now" in raw:   # an answer's; decoded at a phase's end
            self.last_diag = raw

    def diag_values(self) -> dict:
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.serialization import deserialize_message

        if self.last_diag is None:
            return {}
        msg = deserialize_message(self.last_diag, DiagnosticArray)
        return {kv.key: kv.value for s in msg.status if self.ns in s.hardware_id for kv in s.values}

    def publish_world(self, node):
        from plcbf_ros.ros import conversions as conv

        x, obs, mu = self._conv_world
        stamp = node.get_clock().now().to_msg()
        self.pub_state.publish(conv.joint_state_from_state(x, self.world.state_names, stamp))
        self.pub_obs.publish(conv.obstacles_to_cloud(obs, "map", stamp))
        self.pub_fric.publish(self._float64(data=mu))

    def check_alive(self):
        if self.proc.poll() is not None:
            raise SystemExit(f"{self.scenario} filter exited with code {self.proc.returncode} (see {self.log.name})")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


def _nominal(m: int, k: int) -> np.ndarray:
    u = np.zeros(m)
    u[0] = 1e-6 * k                    # unique per command: the answer says which nominal it is
    return u


def _phase(node, tg, rate: float, seconds: float, k0: int) -> tuple:
    """Send nominals at ``rate`` for ``seconds``; returns (row, next k)."""
    from plcbf_ros.ros import conversions as conv

    before = tg.diag_values()
    with tg.lock:
        tg.got.clear()
    sent = {}
    period = 1.0 / rate
    n = max(1, int(round(rate * seconds)))
    last_world = 0.0
    t_next = time.perf_counter()
    k = k0
    for _ in range(n):
        now = time.perf_counter()
        if now - last_world > WORLD_PERIOD_S:
            tg.publish_world(node)
            last_world = now
        delay = t_next - time.perf_counter()
        if delay > 0:
            time.sleep(delay)
        u = _nominal(tg.m, k)
        t_pub = time.perf_counter()
        tg.pub_nom.publish(conv.command_to_msg(u))
        sent[k] = t_pub
        k += 1
        t_next += period
    t_end = time.perf_counter()
    time.sleep(1.0)                     # answers in flight, and the deferred diagnostics
    after = tg.diag_values()
    with tg.lock:
        got = list(tg.got)
    ks = [int(round(v / 1e-6)) for v, _ in got]
    e2e = [(t - sent[kk]) * 1e3 for kk, (_, t) in zip(ks, got) if kk in sent]
    answered = sum(kk in sent for kk in ks)
    out_of_order = sum(1 for a, b in zip(ks, ks[1:]) if b < a)

    def delta(key):
        try:
            return int(after[key]) - int(before.get(key, 0))
        except (KeyError, ValueError):
            return None
    dropped = delta("nominal_dropped")
    row = {"rate_hz": rate, "sent": n, "answered": answered, "dropped": dropped,
           "lost": None if dropped is None else n - answered - dropped, "out_of_order": out_of_order,
           "answered_share": round(answered / n, 4), "answer_hz": round(answered / (t_end - sent[k0]), 1),
           "e2e_p50_ms": _pct(e2e, 50), "e2e_p99_ms": _pct(e2e, 99),
           "node_answer_rate_hz": after.get("answer_rate_hz")}
    return row, k


def run(args) -> dict:
    os.environ["ROS_DOMAIN_ID"] = str(100 + os.getpid() % 100)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from plcbf_ros.ros import conversions as conv

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_dir = os.environ.get("PLCBF_BENCH_LOG_DIR", tempfile.gettempdir())
    rates = [float(r) for r in args.flood_rates.split(",")]
    results = {}
    rclpy.init()
    node = rclpy.create_node("flood_bench")
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    try:
        for scenario in args.scenarios.split(","):
            tg = FloodTarget(scenario, node, env, log_dir)
            try:
                deadline = time.monotonic() + 240
                k = 0
                while True:                     # JIT warm-up and discovery: wait for answers
                    tg.publish_world(node)
                    tg.pub_nom.publish(conv.command_to_msg(_nominal(tg.m, k)))
                    k += 1
                    time.sleep(0.05)
                    with tg.lock:
                        if len(tg.got) >= 5 and tg.last_diag is not None:
                            break
                    tg.check_alive()
                    if time.monotonic() > deadline:
                        raise SystemExit(f"{scenario}: the filter did not answer within 240 s")
                rows = []
                for rate in rates:
                    row, k = _phase(node, tg, rate, args.flood_seconds, k + 1000)
                    tg.check_alive()
                    rows.append(row)
                    print(f"  {scenario:17s} {rate:7.0f} Hz: answered {row['answered']}/{row['sent']} "
                          f"({100 * row['answered_share']:.1f} %), dropped {row['dropped']}, lost {row['lost']}, "
                          f"out of order {row['out_of_order']}, e2e p50 {row['e2e_p50_ms']} p99 {row['e2e_p99_ms']} ms, "
                          f"{row['answer_hz']} answers/s", file=sys.stderr, flush=True)
                ok = [r["rate_hz"] for r in rows if r["answered_share"] >= SUSTAINED]
                results[scenario] = {"rows": rows, "sustainable_hz": max(ok) if ok else None,
                                     "max_answer_hz": max(r["answer_hz"] for r in rows)}
            finally:
                tg.stop()
    finally:
        ex.shutdown(timeout_sec=5.0)
        node.destroy_node()
        rclpy.try_shutdown()
    return results


def main(args) -> int:
    res = run(args)
    for scenario, r in res.items():
        print(f"{scenario}: sustainable {r['sustainable_hz']} Hz (>= {100 * SUSTAINED:.0f} % answered), "
              f"at most {r['max_answer_hz']} answers/s; out-of-order answers "
              f"{sum(row['out_of_order'] for row in r['rows'])}, lost {sum(row['lost'] or 0 for row in r['rows'])}")
    print(json.dumps(res))
    bad = any(row["out_of_order"] for r in res.values() for row in r["rows"])
    return 1 if bad else 0
