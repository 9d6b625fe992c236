"""`nominal_planner` node: the scenario's obstacle-unaware nominal planner (ROS-free logic).

Publishes one nominal_cmd (Float64MultiArray) per received state, i.e. at the simulator's
control rate, and, for planners that plan (the highway MPCC), the planned input sequence on
nominal_plan (Float64MultiArray, dims ('steps', 'inputs'), one row per dt = 0.05 s, row 0 = now),
and, for planners that follow waypoints (the warehouse quadrotor), its path on nominal_path
(nav_msgs/Path in ``frame_id``: the waypoints visited and the current target, oldest first,
target last). Plan and path are published before the command they belong to.
It subscribes friction (std_msgs/Float64) for planners that use the friction estimate. It knows
nothing about obstacles: the safety filter sits between it and the robot.
"""
from __future__ import annotations

import copy
import sys
import time

import numpy as np
from rclpy.node import Node
from nav_msgs.msg import Path
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64, Float64MultiArray

from ..ros import conversions as conv
from ..scenarios import get_scenario
from .common import StartupError, declare_defaults, spin_main

# wait_for_subscribers: publish nothing until each of the three outputs has this many subscribers (the
# launcher passes 2: the filter and the recorder, so the bag holds the episode's first commands; the
# simulator only advances once commands flow, so waiting loses nothing).
DEFAULTS = {"scenario": "double_integrator", "layout_seed": -1, "frame_id": "map", "wait_for_subscribers": 0}


class NominalPlannerNode(Node):
    def __init__(self, **kwargs):
        super().__init__("nominal_planner", automatically_declare_parameters_from_overrides=True, **kwargs)
        declare_defaults(self, DEFAULTS)
        try:
            sc = get_scenario(self.get_parameter("scenario").value)
        except ValueError as exc:
            raise StartupError(self.get_name(), str(exc)) from None
        self.world = sc.world(int(self.get_parameter("layout_seed").value))
        self.planner = sc.planner(self.world)
        self.mu = 1.0
        self._warm_up()
        self.pub = self.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        self.pub_plan = self.create_publisher(Float64MultiArray, "nominal_plan", 10)
        self.pub_path = self.create_publisher(Path, "nominal_path", 10)
        self.frame_id = str(self.get_parameter("frame_id").value)
        self.wait_for = int(self.get_parameter("wait_for_subscribers").value)
        self.create_subscription(JointState, "state", self._on_state, 10)
        self.create_subscription(Float64, "friction", self._on_friction, 10)

    def _warm_up(self):
        """JIT-compile the planner before anything is subscribed, on a copy at the initial state (the planner
        itself keeps no trace of it): otherwise its first command comes seconds late and the filter sees a
        stale nominal right after the first one."""
        t0 = time.perf_counter()
        self.get_logger().info("compiling the planner (JIT warm-up at the initial state)")
        try:
            copy.deepcopy(self.planner).command(np.asarray(self.world.x0, float), 0.0, self.mu)
        except Exception as exc:  # noqa: BLE001 - a warm-up failure only costs the first command's latency
            self.get_logger().warn(f"planner warm-up failed ({exc!r}); the first command will compile it")
        self.get_logger().info(f"planner ready (compiled in {time.perf_counter() - t0:.1f} s)")

    def _on_friction(self, msg):
        if msg.data > 0 and msg.data == msg.data:
            self.mu = float(msg.data)

    def _matched(self) -> bool:
        if self.wait_for <= 0:
            return True
        if all(p.get_subscription_count() >= self.wait_for for p in (self.pub, self.pub_plan, self.pub_path)):
            self.wait_for = 0          # matched once: never wait again
            return True
        return False

    def _on_state(self, msg):
        if not self._matched():
            self.get_logger().info("waiting for the filter and the recorder to subscribe",
                                   throttle_duration_sec=1.0)
            return
        try:
            x = conv.state_from_joint_state(msg, self.world.state_names)
        except conv.MessageError as exc:
            self.get_logger().error(f"state ignored: {exc}", throttle_duration_sec=2.0)
            return
        t = self.get_clock().now().nanoseconds * 1e-9
        u = self.planner.command(x, t, self.mu)
        plan = getattr(self.planner, "plan", None)
        path = getattr(self.planner, "path", None)
        # plan and path first: the filter uses the latest of each with this command
        if plan is not None:
            self.pub_plan.publish(conv.plan_to_msg(plan))
        if path is not None:
            self.pub_path.publish(conv.path_to_msg(path, self.frame_id, self.get_clock().now()))
        self.pub.publish(conv.command_to_msg(u))


def main(args=None) -> int:
    from ..precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()                 # the MPCC linearises the JAX vehicle model in float64
    return spin_main(NominalPlannerNode, args)


if __name__ == "__main__":
    sys.exit(main())
