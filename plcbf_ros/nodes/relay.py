"""`command_relay` node: republishes nominal_cmd unchanged on cmd (the transport-only baseline).

Parameter ``executor``: 'single' (rclpy's SingleThreadedExecutor, default) or 'lean'
(nodes/lean_spin.py, the safety filter's loop) to measure the loop itself; ``realtime_priority``
as the safety filter's (SCHED_FIFO, 0 = off).
"""
from __future__ import annotations

import sys

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from .common import qos_by_name, set_realtime_priority, spin_main


class RelayNode(Node):
    def __init__(self, **kwargs):
        super().__init__("command_relay", **kwargs)
        self.executor_kind = self.declare_parameter("executor", "single").value
        if self.executor_kind not in ("single", "lean"):
            raise ValueError(f"executor: unknown '{self.executor_kind}' (known: ['single', 'lean'])")
        q = qos_by_name("reliable", "qos")
        self.pub = self.create_publisher(Float64MultiArray, "cmd", q)
        self.create_subscription(Float64MultiArray, "nominal_cmd", self.pub.publish, q)
        set_realtime_priority(self.declare_parameter("realtime_priority", 0).value, self.get_logger())


def main(args=None) -> int:
    return spin_main(RelayNode, args, executor=lambda node: node.executor_kind)


if __name__ == "__main__":
    sys.exit(main())
