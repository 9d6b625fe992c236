"""ROS transport + filter latency: a bare relay vs the safety_filter node, measured side by side.

    .venv/bin/python bench/ros_latency.py [--count 2000] [--rate 100] [--block 50]
                                          [--control-compute-ms MS] [--realtime-priority N]
    .venv/bin/python bench/ros_latency.py --flood ...   (the overload benchmark: bench/ros_flood.py)

Both nodes run as separate processes on one isolated DDS domain, each under its own namespace
(/relay, /filter). This process sends nominal commands at `rate` Hz to one target at a time, in
alternating blocks of `block` commands (order relay, filter, filter, relay, ... so that a linear
drift of the machine hits both alike), until each target has `count` measured commands. The first
`--block-warmup` commands of every block are sent but not measured (the first command after a
pause finds cold caches, which steady 100 Hz operation does not). During a block this process also
publishes a fixed state far from the obstacle and a one-obstacle cloud at 20 Hz to the target's
namespace. The nominal is safe there, so the filter returns it unchanged and every reply is matched
to its command by value.

The filter's own figures come from its /diagnostics (recorded by a separate collector process, so
that parsing them does not compete with receiving the commands): `solve_time_ms` (the filter
step) and `node_latency_ms` (nominal callback entry to filtered command published). Per command:
  e2e      = reply received - nominal published (perf_counter in this process),
  overhead = e2e - the filter's solve time,
and `overhead_ratio` = overhead p99 / relay e2e p99 over the pooled samples, with a 90 % interval
from a bootstrap over the block pairs (it says how far the ratio moves with the machine's noise).

`--control-compute-ms MS` adds a third target: the relay with `emulate_compute_ms:=MS` (it
busy-waits MS before republishing). With MS near the filter's compute p50 it shows what a node that
holds a core that long costs in transport, with none of the filter's code; its `ratio` is
(e2e - MS) p99 / relay p99.

Ends with one JSON line.
"""
from __future__ import annotations

import argparse
import gc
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


def collect_diagnostics(outfile: str) -> int:
    """Child process: solve_time_ms and node_latency_ms per nominal from /diagnostics until SIGINT."""
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray

    from plcbf_ros.nodes.common import qos_by_name
    from plcbf_ros.runtime import given

    rclpy.init()
    node = rclpy.create_node("latency_bench_diagnostics")
    got = {}

    def on_diag(msg):
        for st in msg.status:
            vals = given({kv.key: kv.value for kv in st.values})
            if "solve_time_ms" in vals and "nominal" in vals:
                got[vals["nominal"]] = (float(vals["solve_time_ms"]), _float_or_nan(vals.get("node_latency_ms")))

    node.create_subscription(DiagnosticArray, "/diagnostics", on_diag, qos_by_name("reliable", "qos", depth=200))
    gc.disable()
    try:
        rclpy.spin(node)
    except KeyboardInterrupt:
        pass
    finally:
        with open(outfile, "w") as fh:
            json.dump(got, fh)
        rclpy.try_shutdown()
    return 0


def _float_or_nan(v) -> float:
    try:
        return float(v)
    except (TypeError, ValueError):
        return float("nan")


def _key(values):
    return tuple(round(float(v), 12) for v in values)


class Target:
    """One node process under its own namespace, and this process's endpoints for it."""

    def __init__(self, name: str, module: str, args: list, node, qos, log_dir: str, env: dict):
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import Float64MultiArray

        self.name, self.ns = name, f"/{name}"
        self.log = open(os.path.join(log_dir, f"ros_latency_{name}.log"), "w")
        self.proc = subprocess.Popen([sys.executable, "-m", module, "--ros-args", "-r", f"__ns:={self.ns}", *args],
                                     env=env, stdout=self.log, stderr=subprocess.STDOUT, start_new_session=True)
        self.pub_nom = node.create_publisher(Float64MultiArray, f"{self.ns}/nominal_cmd", qos)
        self.pub_state = node.create_publisher(JointState, f"{self.ns}/state", qos)
        self.pub_obs = node.create_publisher(PointCloud2, f"{self.ns}/obstacles", qos)
        self.got: dict = {}
        self.lock = threading.Lock()
        node.create_subscription(Float64MultiArray, f"{self.ns}/cmd", self._on_cmd, qos)
        self.blocks: list = []      # per block: {key: t_published}
        self.world_before: dict = {}  # key: state/obstacles published in the same period, before it

    def _on_cmd(self, msg):
        t = time.perf_counter()
        with self.lock:
            self.got.setdefault(_key(msg.data), t)

    def check_alive(self):
        if self.proc.poll() is not None:
            raise SystemExit(f"{self.name} exited with code {self.proc.returncode} (see {self.log.name})")

    def stop(self):
        if self.proc.poll() is None:
            self.proc.send_signal(signal.SIGINT)
            try:
                self.proc.wait(15)
            except subprocess.TimeoutExpired:
                self.proc.kill()
        self.log.close()


def _pct(a, q):
    return round(float(np.percentile(a, q)), 4) if len(a) else None


def _order(cycle: int, names: list) -> list:
    """Blocks of one cycle: ABBA for two targets, a rotation for more."""
    if len(names) == 2:
        return names if cycle % 2 == 0 else names[::-1]
    k = cycle % len(names)
    return names[k:] + names[:k]


def run(args) -> dict:
    domain = 100 + os.getpid() % 100
    os.environ["ROS_DOMAIN_ID"] = str(domain)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    import rclpy
    from rclpy.executors import SingleThreadedExecutor

    from plcbf_ros.nodes.common import qos_by_name
    from plcbf_ros.ros import conversions as conv

    env = dict(os.environ, PYTHONUNBUFFERED="1")
    log_dir = os.environ.get("PLCBF_BENCH_LOG_DIR", tempfile.gettempdir())
    rt = ["-p", f"realtime_priority:={args.realtime_priority}"]
    specs = [("relay", "plcbf_ros.nodes.relay", [*rt, *args.relay_args.split()]),
             ("filter", "plcbf_ros.nodes.safety_filter",
              ["--params-file", str(ROOT / "config" / "double_integrator.yaml"), "-p", "nominal_timeout:=0.0",
               "-p", "rollout_marker_period:=1000.0", *rt, *args.filter_args.split()])]
    if args.control_compute_ms > 0:
        specs.append(("control", "plcbf_ros.nodes.relay",
                      [*rt, "-p", f"emulate_compute_ms:={args.control_compute_ms}", *args.relay_args.split()]))
    diag_file = tempfile.NamedTemporaryFile(suffix=".json", delete=False).name
    collector = subprocess.Popen([sys.executable, __file__, "--collect-diag", diag_file], env=env,
                                 stdout=subprocess.DEVNULL, stderr=subprocess.STDOUT)
    rclpy.init()
    node = rclpy.create_node("latency_bench")
    qos = qos_by_name("reliable", "qos", depth=100)
    targets = {name: Target(name, module, extra, node, qos, log_dir, env) for name, module, extra in specs}
    ex = SingleThreadedExecutor()
    ex.add_node(node)
    threading.Thread(target=ex.spin, daemon=True).start()
    x = np.array([-20.0, 5.0, 0.0, 0.0])
    obstacle = np.array([[0, 0, 0, 0, 0, 0, 1.0]])

    def publish_world(tg):
        stamp = node.get_clock().now().to_msg()
        tg.pub_state.publish(conv.joint_state_from_state(x, ("px", "py", "vx", "vy"), stamp))
        tg.pub_obs.publish(conv.obstacles_to_cloud(obstacle, "map", stamp))

    try:
        # Wait until every target answers (JIT warm-up, discovery); probe values are never measured.
        deadline = time.monotonic() + 180
        probe = 0
        for tg in targets.values():
            while True:
                publish_world(tg)
                probe += 1
                tg.pub_nom.publish(conv.command_to_msg(np.array([1e-3, -1e-3 * probe])))
                time.sleep(0.05)
                with tg.lock:
                    if tg.got:
                        break
                tg.check_alive()
                if time.monotonic() > deadline:
                    raise SystemExit(f"{tg.name} did not answer within 180 s")
        for tg in targets.values():
            with tg.lock:
                tg.got.clear()
        print(f"targets ready: {list(targets)}; {args.count} commands each in blocks of {args.block} "
              f"at {args.rate} Hz", file=sys.stderr, flush=True)

        gc.collect()
        gc.disable()                        # no collector pause in this process while it timestamps
        period = 1.0 / args.rate
        n_blocks = max(1, -(-args.count // args.block))
        k = 0
        for cycle in range(n_blocks):
            for name in _order(cycle, list(targets)):
                tg = targets[name]
                tg.check_alive()
                sent = {}
                publish_world(tg)
                last_world = time.perf_counter()
                t_next = last_world + period
                for i in range(args.block_warmup + args.block):
                    world = time.perf_counter() - last_world > WORLD_PERIOD_S
                    if world:
                        publish_world(tg)
                        last_world = time.perf_counter()
                    u = np.array([0.1 + 1e-6 * k, -0.05 - 1e-6 * k])
                    k += 1
                    delay = t_next - time.perf_counter()
                    if delay > 0:
                        time.sleep(delay)   # sleeping releases the GIL for the receiving thread
                    t_pub = time.perf_counter()
                    tg.pub_nom.publish(conv.command_to_msg(u))
                    if i >= args.block_warmup:
                        sent[_key(u)] = t_pub
                        tg.world_before[_key(u)] = world
                    t_next += period
                tg.blocks.append(sent)
            print(f"\r  block {cycle + 1}/{n_blocks}", end="", file=sys.stderr, flush=True)
        print(file=sys.stderr)
        time.sleep(0.5)
        gc.enable()
    finally:
        for tg in targets.values():
            tg.stop()
        ex.shutdown(timeout_sec=5.0)
        node.destroy_node()
        rclpy.try_shutdown()
        collector.send_signal(signal.SIGINT)
        diag = {}
        try:
            collector.wait(20)
            with open(diag_file) as fh:
                diag = {_key(float(v) for v in k.split(",")): tuple(vals) for k, vals in json.load(fh).items()}
        except (subprocess.TimeoutExpired, OSError, ValueError):
            collector.kill()
        os.unlink(diag_file)
    if args.dump:
        dump(args.dump, targets, diag)
    return summarise(targets, diag, args)


def dump(path: str, targets: dict, diag: dict) -> None:
    rows = []
    for ti, tg in enumerate(targets.values()):
        for bi, sent in enumerate(tg.blocks):
            for i, (key, t) in enumerate(sent.items()):
                e2e = (tg.got[key] - t) * 1e3 if key in tg.got else np.nan
                solve, lat = diag.get(key, (np.nan, np.nan))
                rows.append((ti, bi, i, t, e2e, solve, lat, tg.world_before.get(key, False)))
    np.savez(path, targets=np.array(list(targets)), rows=np.array(rows, dtype=float),
             columns=np.array(["target", "block", "index", "t_pub", "e2e_ms", "solve_ms", "node_latency_ms", "world"]))


def _block_samples(tg, diag=None):
    """Per block: e2e (ms), and for the filter solve / node latency (ms) of the answered commands."""
    out = []
    for sent in tg.blocks:
        e2e, solve, lat = [], [], []
        for key, t in sent.items():
            if key not in tg.got:
                continue
            if diag is not None:
                if key not in diag:
                    continue
                solve.append(diag[key][0])
                lat.append(diag[key][1])
            e2e.append((tg.got[key] - t) * 1e3)
        out.append({"e2e": np.array(e2e), "solve": np.array(solve), "latency": np.array(lat),
                    "missed": sum(1 for key in sent if key not in tg.got)})
    return out


def _bootstrap_ratio(num_blocks, den_blocks, reps: int = 1000, seed: int = 0):
    """5th / 95th percentile of p99(pooled num) / p99(pooled den) over resampled block pairs."""
    rng = np.random.default_rng(seed)
    n = min(len(num_blocks), len(den_blocks))
    ratios = []
    for _ in range(reps):
        idx = rng.integers(0, n, n)
        num = np.concatenate([num_blocks[i] for i in idx])
        den = np.concatenate([den_blocks[i] for i in idx])
        if len(num) and len(den):
            ratios.append(np.percentile(num, 99) / np.percentile(den, 99))
    return [round(float(np.percentile(ratios, 5)), 3), round(float(np.percentile(ratios, 95)), 3)] if ratios else None


def summarise(targets: dict, diag: dict, args) -> dict:
    relay = _block_samples(targets["relay"])
    filt = _block_samples(targets["filter"], diag)
    r_e2e = np.concatenate([b["e2e"] for b in relay])
    f_e2e = np.concatenate([b["e2e"] for b in filt])
    f_solve = np.concatenate([b["solve"] for b in filt])
    f_lat = np.concatenate([b["latency"] for b in filt])
    f_over_blocks = [b["e2e"] - b["solve"] for b in filt]
    f_over = np.concatenate(f_over_blocks)
    relay_p99 = _pct(r_e2e, 99)
    answered = sum(len(b) for b in targets["filter"].blocks) - sum(b["missed"] for b in filt)
    res = {
        "count": len(f_e2e), "relay_count": len(r_e2e), "rate_hz": args.rate, "block": args.block,
        "blocks": len(filt), "block_warmup": args.block_warmup,
        "p50_ms": _pct(f_e2e, 50), "p99_ms": _pct(f_e2e, 99),
        "filter_p50_ms": _pct(f_solve, 50), "filter_p99_ms": _pct(f_solve, 99),
        "node_latency_p50_ms": _pct(f_lat, 50), "node_latency_p99_ms": _pct(f_lat, 99),
        "node_extra_p50_ms": _pct(f_lat - f_solve, 50), "node_extra_p99_ms": _pct(f_lat - f_solve, 99),
        "overhead_p50_ms": _pct(f_over, 50), "overhead_p99_ms": _pct(f_over, 99),
        "relay_p50_ms": _pct(r_e2e, 50), "relay_p99_ms": relay_p99,
        "overhead_ratio": round(_pct(f_over, 99) / relay_p99, 3) if relay_p99 and len(f_over) else None,
        "overhead_ratio_ci90": _bootstrap_ratio(f_over_blocks, [b["e2e"] for b in relay]),
        "missed": sum(b["missed"] for b in filt), "relay_missed": sum(b["missed"] for b in relay),
        "without_diagnostics": answered - len(f_e2e),
        "filter_args": args.filter_args, "relay_args": args.relay_args, "realtime_priority": args.realtime_priority,
    }
    if "control" in targets:
        ctl = _block_samples(targets["control"])
        c_blocks = [b["e2e"] - args.control_compute_ms for b in ctl]
        c_over = np.concatenate(c_blocks)
        res["control"] = {
            "compute_ms": args.control_compute_ms, "e2e_p50_ms": _pct(c_over + args.control_compute_ms, 50),
            "overhead_p50_ms": _pct(c_over, 50), "overhead_p99_ms": _pct(c_over, 99),
            "ratio": round(_pct(c_over, 99) / relay_p99, 3) if relay_p99 and len(c_over) else None,
            "ratio_ci90": _bootstrap_ratio(c_blocks, [b["e2e"] for b in relay]),
            "missed": sum(b["missed"] for b in ctl)}
    return res


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--count", type=int, default=2000, help="measured nominal commands per target")
    ap.add_argument("--rate", type=float, default=100.0)
    ap.add_argument("--block", type=int, default=50, help="measured commands per block (targets alternate blocks)")
    ap.add_argument("--block-warmup", type=int, default=2, help="commands sent unmeasured at the start of each block")
    ap.add_argument("--control-compute-ms", type=float, default=0.0,
                    help="also measure the relay busy-waiting this long per command (0 = off)")
    ap.add_argument("--filter-args", default="", help="extra --ros-args for the filter, e.g. '-p executor:=single'")
    ap.add_argument("--relay-args", default="", help="extra --ros-args for the relay, e.g. '-p executor:=lean'")
    ap.add_argument("--dump", default="", help="write every measured command (target, block, index, e2e, solve, "
                                               "node latency, world published just before) to this .npz")
    ap.add_argument("--realtime-priority", type=int, default=0,
                    help="SCHED_FIFO priority for every node (their realtime_priority parameter; 0 = normal scheduling)")
    ap.add_argument("--flood", action="store_true",
                    help="the overload benchmark instead (bench/ros_flood.py): nominals at rising rates per scenario")
    ap.add_argument("--scenarios", default="double_integrator,highway,quadrotor", help="--flood: scenarios")
    ap.add_argument("--flood-rates", default="50,100,200,400,800,1600", help="--flood: nominal rates (Hz)")
    ap.add_argument("--flood-seconds", type=float, default=4.0, help="--flood: seconds per rate")
    args = ap.parse_args(argv)
    if args.flood:
        import ros_flood

        return ros_flood.main(args)
    if args.count < 1 or args.block < 1 or args.block_warmup < 0 or args.rate <= 0:
        ap.error("--count and --block must be >= 1, --block-warmup >= 0, --rate > 0")
    res = run(args)
    ctl = res.get("control")
    print(f"relay: p50 {res['relay_p50_ms']} ms p99 {res['relay_p99_ms']} ms | filter node: e2e p50 {res['p50_ms']} "
          f"p99 {res['p99_ms']} ms, compute p50 {res['filter_p50_ms']} ms (node latency p50 "
          f"{res['node_latency_p50_ms']} ms), overhead p50 {res['overhead_p50_ms']} p99 {res['overhead_p99_ms']} ms | "
          f"overhead_ratio {res['overhead_ratio']} (90 % {res['overhead_ratio_ci90']}), missed {res['missed']}"
          + (f" | control ({ctl['compute_ms']} ms busy): overhead p99 {ctl['overhead_p99_ms']} ms, ratio "
             f"{ctl['ratio']} (90 % {ctl['ratio_ci90']})" if ctl else ""))
    print(json.dumps(res))
    return 0


if __name__ == "__main__":
    if len(sys.argv) > 1 and sys.argv[1] == "--collect-diag":
        sys.exit(collect_diagnostics(sys.argv[2]))
    sys.exit(main())
