"""`twist_adapter` node: lets a planner that speaks geometry_msgs/Twist (or TwistStamped) use the
safety filter with the unicycle model (config/unicycle.yaml).

    planner --cmd_vel_nominal (Twist)--> twist_adapter --nominal_cmd (Float64MultiArray [v, omega])--> safety_filter
    base    <--cmd_vel (Twist)---------- twist_adapter <--cmd (Float64MultiArray [v, omega])---------- safety_filter

Parameters: ``stamped`` (false: Twist in and out; true: TwistStamped, as Nav2 with
``enable_stamped_cmd_vel``), ``frame_id`` (the output frame when the input has none, default
base_link), ``qos`` (reliable | best_effort for all four topics). Stamps are preserved: an output
TwistStamped carries the stamp and frame of the nominal the filter answered (the latest one; the
filter answers the newest nominal). A nonzero linear.y/z or angular.x/y cannot be commanded through
the unicycle and is dropped with a throttled warning; a non-finite Twist is not forwarded (the
filter's nominal timeout then makes it publish its fallback). Topic names are relative: remap them.
"""
from __future__ import annotations

import sys

from geometry_msgs.msg import Twist, TwistStamped
from rclpy.node import Node
from std_msgs.msg import Float64MultiArray

from ..ros.conversions import MessageError, command_from_msg, command_to_msg
from ..ros.twist import input_from_twist, twist_from_input
from .common import qos_by_name, spin_main

WARN_PERIOD_S = 5.0


class TwistAdapterNode(Node):
    def __init__(self, **kwargs):
        super().__init__("twist_adapter", **kwargs)
        self.stamped = self.declare_parameter("stamped", False).value
        if not isinstance(self.stamped, bool):
            raise ValueError(f"stamped: must be true or false, got {self.stamped!r}")
        self.frame_id = str(self.declare_parameter("frame_id", "base_link").value)
        q = qos_by_name(self.declare_parameter("qos", "reliable").value, "qos")
        kind = TwistStamped if self.stamped else Twist
        self.pub_nominal = self.create_publisher(Float64MultiArray, "nominal_cmd", q)
        self.pub_cmd_vel = self.create_publisher(kind, "cmd_vel", q)
        self.create_subscription(kind, "cmd_vel_nominal", self._on_twist, q)
        self.create_subscription(Float64MultiArray, "cmd", self._on_cmd, q)
        self.last_stamp, self.last_frame = None, self.frame_id
        self.forwarded = self.answered = self.rejected = 0

    def _warn(self, text: str) -> None:
        self.get_logger().warning(text, throttle_duration_sec=WARN_PERIOD_S)

    def _on_twist(self, msg) -> None:
        try:
            tin = input_from_twist(msg)
        except MessageError as exc:
            self.rejected += 1
            self._warn(f"nominal twist not forwarded: {exc}")
            return
        if tin.dropped:
            self._warn(f"nominal twist: {', '.join(tin.dropped)} nonzero, dropped (the unicycle commands "
                       "linear.x and angular.z only)")
        self.last_stamp = tin.stamp if self.stamped else self.get_clock().now().to_msg()
        self.last_frame = tin.frame_id or self.frame_id
        self.pub_nominal.publish(command_to_msg(tin.u))
        self.forwarded += 1

    def _on_cmd(self, msg) -> None:
        try:
            u = command_from_msg(msg, 2)
        except MessageError as exc:
            self._warn(f"filtered command not converted ({exc}); publishing a zero twist")
            u = (0.0, 0.0)
        self.pub_cmd_vel.publish(twist_from_input(u, self.stamped, self.last_stamp, self.last_frame))
        self.answered += 1


def main(args=None) -> int:
    return spin_main(TwistAdapterNode, args)


if __name__ == "__main__":
    sys.exit(main())
