"""`command_relay` node: republishes nominal_cmd unchanged on cmd (the transport-only baseline)."""
from __future__ import annotations

import sys

from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from .common import qos_by_name, spin_main


class RelayNode(Node):
    def __init__(self, **kwargs):
        super().__init__("command_relay", **kwargs)
        q = qos_by_name("reliable", "qos")
        self.pub = self.create_publisher(Float64MultiArray, "cmd", q)
        self.create_subscription(Float64MultiArray, "nominal_cmd", self.pub.publish, q)


def main(args=None) -> int:
    return spin_main(RelayNode, args)


if __name__ == "__main__":
    sys.exit(main())
