"""`simulator` node: integrates a scenario world (ROS-free, plcbf_ros.scenarios) at a fixed rate.

Publishes state (JointState), obstacles inside the sensing range (PointCloud2), friction
(Float64), /clock (simulated time) and ~/clearance (Float64, true clearance to the nearest
obstacle). Subscribes cmd (Float64MultiArray) and holds the last command, like a robot's controller; without a
fresh command for ``cmd_timeout`` wall seconds it applies ``timeout_action`` (``safe_action``: the
world's brake law on the true state, hover for the quadrotor; ``hold``: keeps the last command, what a
robot without a command timeout does; cmd_timeout 0 also holds), the model of a ros2_control
controller's command timeout or PX4's offboard-loss failsafe. Simulated time only advances once the first command
has arrived, so start-up order does not matter. The episode ends on collision (if
stop_on_collision), goal reached, or max_steps; the node then writes ``summary_path`` (JSON) and exits.

With ``perception_file`` (the ``perception:`` section of a perception file, e.g.
config/highway_perception.yaml, its errors times ``perception_scale``, seeded by ``perception_seed``:
scenarios/perception.py) state, obstacles and friction carry the perceived world, each state message
stamped with the time it was measured (the stamp of the tick ``latency`` earlier, so the filter's
``predict_state_to_now`` can compensate the age; the model's own ``compensate_latency`` is not applied
here), and the truth goes out on
~/true_state (JointState) and ~/true_obstacles (PointCloud2) for the bag
(``plcbf-record --all --topics simulator/true_state simulator/true_obstacles``).
"""
from __future__ import annotations

import json
import sys
import time

import numpy as np
import rclpy
from rclpy.task import Future
from rclpy.node import Node
from rosgraph_msgs.msg import Clock
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64, Float64MultiArray

from ..ros import conversions as conv
from ..scenarios import get_scenario
from .common import StartupError, declare_defaults, qos_by_name

TIMEOUT_ACTIONS = ("safe_action", "hold")
# The robot's command timeout per scenario [wall s, whatever the rate_factor: a faster-than-real-time
# run gets more periods of slack, so that the node's scheduling jitter on a loaded machine does not fire it]. The quadrotor's commands are motor forces (torques):
# a command held for 0.5 s after its filter froze tumbled it (roll/pitch rates of 5 rad/s), so its
# controller gives up after 3 periods; a car's rate commands and a point mass's accelerations tolerate 0.5 s.
CMD_TIMEOUTS = {"quadrotor": 0.15}
DEFAULT_CMD_TIMEOUT = 0.5
DEFAULTS = {"scenario": "double_integrator", "layout_seed": -1, "rate_factor": 1.0,
            "cmd_timeout": -1.0,           # wall s without a command before timeout_action (0: never; < 0: the
                                           # scenario's, CMD_TIMEOUTS)
            "timeout_action": "safe_action",   # safe_action (world.brake) | hold (keep the last command)
            "max_steps": 800,
            "stop_on_collision": True, "stop_on_goal": True, "summary_path": "", "frame_id": "map",
            "publish_clock": True,
            "perception_file": "", "perception_scale": 1.0, "perception_seed": 0}


class SimulatorNode(Node):
    def __init__(self, **kwargs):
        super().__init__("simulator", automatically_declare_parameters_from_overrides=True, **kwargs)
        declare_defaults(self, DEFAULTS)
        p = {k: self.get_parameter(k).value for k in DEFAULTS}
        try:
            self.world = get_scenario(p["scenario"]).world(int(p["layout_seed"]))
            if not p["rate_factor"] > 0:
                raise ValueError(f"rate_factor: must be > 0, got {p['rate_factor']}")
            if p["timeout_action"] not in TIMEOUT_ACTIONS:
                raise ValueError(f"timeout_action: unknown '{p['timeout_action']}' (known: {list(TIMEOUT_ACTIONS)})")
            if isinstance(p["cmd_timeout"], bool) or not isinstance(p["cmd_timeout"], (int, float)) \
                    or not np.isfinite(p["cmd_timeout"]):
                raise ValueError(f"cmd_timeout: must be a number of seconds (0: never, < 0: the scenario's), "
                                 f"got {p['cmd_timeout']!r}")
            if p["cmd_timeout"] < 0:
                p["cmd_timeout"] = CMD_TIMEOUTS.get(p["scenario"], DEFAULT_CMD_TIMEOUT)
            self.perception = self._perception(p)
        except ValueError as exc:
            raise StartupError(self.get_name(), str(exc)) from None
        self.p = p
        self.x = np.array(self.world.x0, float)
        self.t = 0.0
        self.steps = 0
        self.u = None
        self.u_stamp = -np.inf
        self.started = False
        self.collided = False
        self.min_clearance = self.world.clearance(self.x, 0.0)
        # JIT warm-up (the highway's RK4 step): compiled on the first real step it stalled the episode for
        # ~0.6 s right after the first command, and the filter saw a stale nominal. The result is discarded.
        self.world.step(self.x, np.zeros(len(self.world.input_names)))
        self.world.brake(self.x)
        self.brake_steps = 0
        self.cmd_timeouts = 0          # times the command stream timed out (each a run of brake steps)
        self._braking_since = 0
        self.done = Future()
        self.pub_state = self.create_publisher(JointState, "state", qos_by_name("reliable", "state_qos"))
        self.pub_obs = self.create_publisher(PointCloud2, "obstacles", 10)
        self.pub_fric = self.create_publisher(Float64, "friction", 10)
        self.pub_clear = self.create_publisher(Float64, "~/clearance", 10)
        self.pub_clock = self.create_publisher(Clock, "/clock", 10) if p["publish_clock"] else None
        self._stamps = []              # the stamps of the last ticks: a late state carries its own
        if self.perception is not None:
            self.pub_true_state = self.create_publisher(JointState, "~/true_state", 10)
            self.pub_true_obs = self.create_publisher(PointCloud2, "~/true_obstacles", 10)
        self.create_subscription(Float64MultiArray, "cmd", self._on_cmd, 10)
        self.create_timer(self.world.dt / float(p["rate_factor"]), self._tick)
        self.get_logger().info(f"simulating '{p['scenario']}' at {1.0 / self.world.dt:.0f} Hz x {p['rate_factor']}, "
                               f"cmd_timeout {p['cmd_timeout']:g} s then {p['timeout_action']}")

    def _perception(self, p):
        """The Perception of ``perception_file`` (None without one); ValueError naming the problem."""
        if not p["perception_file"]:
            return None
        import dataclasses
        from pathlib import Path

        from ..config import ConfigError, load_yaml
        from ..scenarios.perception import PERCEPTION_STREAM, Perception, PerceptionModel

        path = Path(str(p["perception_file"]))
        if not path.is_file():
            raise ValueError(f"perception_file: no such file {path}")
        scale = p["perception_scale"]
        if isinstance(scale, bool) or not isinstance(scale, (int, float)) or not scale >= 0:
            raise ValueError(f"perception_scale: must be a number >= 0, got {scale!r}")
        try:
            raw = load_yaml(path, key=str(path)) or {}
        except ConfigError as exc:
            raise ValueError(str(exc)) from None
        model = PerceptionModel.from_dict(raw.get("perception"), self.world.state_names).scaled(float(scale))
        model = dataclasses.replace(model, compensate_latency=False)
        rng = np.random.default_rng([int(p["perception_seed"]), PERCEPTION_STREAM])
        return Perception(model, self.world.state_names, self.world.dt, rng,
                          getattr(self.world, "n_map_obstacles", 0))

    def _on_cmd(self, msg):
        try:
            u = conv.command_from_msg(msg, len(self.world.input_names))
        except conv.MessageError as exc:
            self.get_logger().error(f"cmd ignored: {exc}", throttle_duration_sec=2.0)
            return
        self.u, self.u_stamp = u, time.monotonic()
        self.started = True

    def _publish(self):
        stamp_ns = int(round(self.t * 1e9))
        if self.pub_clock is not None:
            c = Clock()
            c.clock = conv.to_time_msg(stamp_ns)
            self.pub_clock.publish(c)
        now = self.get_clock().now()
        stamp = now.to_msg()
        frame = self.p["frame_id"]
        obs, mu = self.world.visible_obstacles(self.x, self.t), float(self.world.friction(self.x))
        if self.perception is None:
            x_pub, obs_pub, mu_pub, measured = self.x, obs, mu, stamp
        else:
            x_pub, obs_pub, mu_pub = self.perception.observe(self.x, obs, mu)
            self._stamps.append(stamp)
            measured = self._stamps[max(len(self._stamps) - 1 - self.perception.lag, 0)]
            del self._stamps[:-(self.perception.lag + 1)]
            self.pub_true_state.publish(conv.joint_state_from_state(self.x, self.world.state_names, stamp, frame))
            self.pub_true_obs.publish(conv.obstacles_to_cloud(obs, frame, stamp))
        self.pub_state.publish(conv.joint_state_from_state(x_pub, self.world.state_names, measured, frame))
        self.pub_obs.publish(conv.obstacles_to_cloud(obs_pub, frame, measured))
        self.pub_fric.publish(Float64(data=float(mu_pub)))
        self.pub_clear.publish(Float64(data=float(self.world.clearance(self.x, self.t))))

    def _tick(self):
        if self.done.done():
            return
        if self.started:
            timeout = float(self.p["cmd_timeout"])
            fresh = timeout <= 0 or self.p["timeout_action"] == "hold" or \
                time.monotonic() - self.u_stamp <= timeout
            u = self.u if fresh else self.world.brake(self.x)
            if not fresh and self.brake_steps == self._braking_since:
                self.cmd_timeouts += 1
                self.get_logger().warn(f"no command for {timeout:g} s: {self.p['timeout_action']} "
                                       f"(t = {self.t:.2f} s)")
            self.brake_steps += 0 if fresh else 1
            self._braking_since = self.brake_steps if fresh else self._braking_since
            self.x = self.world.step(self.x, u)
            self.t += self.world.dt
            self.steps += 1
            c = self.world.clearance(self.x, self.t)
            self.min_clearance = min(self.min_clearance, c)
            if c < 0 and not self.collided:
                self.collided = True
                self.get_logger().error(f"collision at t = {self.t:.2f} s, clearance {c:.3f} m")
        self._publish()
        goal = self.world.goal_reached(self.x)
        if (self.collided and self.p["stop_on_collision"]) or (goal and self.p["stop_on_goal"]) \
                or self.steps >= int(self.p["max_steps"]):
            self.finish(goal)

    def summary(self, goal=None) -> dict:
        return {"scenario": self.p["scenario"], "collided": bool(self.collided),
                "min_clearance_m": float(self.min_clearance), "steps": int(self.steps), "sim_time_s": self.t,
                "goal_reached": bool(self.world.goal_reached(self.x) if goal is None else goal),
                "brake_steps_without_cmd": int(self.brake_steps), "cmd_timeouts": int(self.cmd_timeouts), "final_state": [float(v) for v in self.x]}

    def finish(self, goal=None):
        if self.done.done():
            return
        s = self.summary(goal)
        if self.p["summary_path"]:
            with open(self.p["summary_path"], "w") as fh:
                json.dump(s, fh)
        self.get_logger().info(f"episode finished: {s}")
        self.done.set_result(s)

    def close(self):
        self.finish()


def main(args=None) -> int:
    from rclpy.executors import ExternalShutdownException

    from ..precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()                 # the world's JAX dynamics integrate in float64
    from .common import init_or_report

    if not init_or_report(args):
        return 2
    node = None
    try:
        node = SimulatorNode()
        rclpy.spin_until_future_complete(node, node.done)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        print(f"[simulator] startup failed: {exc}", file=sys.stderr, flush=True)
        return 2
    finally:
        if node is not None:
            node.close()
            node.destroy_node()
        rclpy.try_shutdown()
    return 0


if __name__ == "__main__":
    sys.exit(main())
