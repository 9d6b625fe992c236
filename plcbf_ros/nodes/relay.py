"""`command_relay` node: republishes nominal_cmd unchanged on cmd (the transport-only baseline).

Parameters: ``executor``: 'single' (rclpy's SingleThreadedExecutor, default) or 'lean'
(nodes/lean_spin.py, the safety filter's loop) to measure the loop itself; ``realtime_priority``
as the safety filter's (SCHED_FIFO, 0 = off); ``emulate_compute_ms`` (default 0): busy-wait this
long in the callback before republishing. The last one is a benchmark control: a node that holds
a core for as long as the filter's step, with none of the filter's code (bench/ros_latency.py).
"""
from __future__ import annotations

import sys
import time

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from .common import qos_by_name, set_realtime_priority, spin_main


class RelayNode(Node):
    def __init__(self, **kwargs):
        super().__init__("command_relay", **kwargs)
        self.executor_kind = self.declare_parameter("executor", "single").value
        if self.executor_kind not in ("single", "lean"):
            raise ValueError(f"executor: unknown '{self.executor_kind}' (known: ['single', 'lean'])")
        busy = self.declare_parameter("emulate_compute_ms", 0.0).value
        if isinstance(busy, bool) or not isinstance(busy, (int, float)) or not 0 <= busy <= 1000:
            raise ValueError(f"emulate_compute_ms: must be a number in [0, 1000], got {busy!r}")
        self.busy_s = float(busy) * 1e-3
        q = qos_by_name("reliable", "qos")
        self.pub = self.create_publisher(Float64MultiArray, "cmd", q)
        self.create_subscription(Float64MultiArray, "nominal_cmd", self._on_nominal if self.busy_s else self.pub.publish, q)
        set_realtime_priority(self.declare_parameter("realtime_priority", 0).value, self.get_logger())

    def _on_nominal(self, msg):
        until = time.perf_counter() + self.busy_s
        while time.perf_counter() < until:
            pass
        self.pub.publish(msg)


def main(args=None) -> int:
    return spin_main(RelayNode, args, executor=lambda node: node.executor_kind)


if __name__ == "__main__":
    sys.exit(main())
