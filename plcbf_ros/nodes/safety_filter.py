"""`safety_filter` node: nominal_cmd in, PL-CBF filtered cmd out (Alg. 1 per nominal command).

Subscribes (relative names, so the node runs under a namespace):
  state (sensor_msgs/JointState, names = model state names), obstacles (sensor_msgs/PointCloud2,
  fields x y z vx vy vz radius), friction (std_msgs/Float64), nominal_cmd and nominal_plan
  (std_msgs/Float64MultiArray), nominal_path (nav_msgs/Path: the nominal planner's waypoints,
  oldest first, current target last; the waypoint and retrace policies follow it).
Publishes: cmd (std_msgs/Float64MultiArray), /diagnostics (diagnostic_msgs/DiagnosticArray),
  ~/selected_policy (std_msgs/String), ~/rollouts (visualization_msgs/MarkerArray, rate-limited, in
  the state message's frame, ``frame_id`` when it names none; with ``sensing_range`` > 0 also the sensing disk), ~/selected_rollout (nav_msgs/Path),
  ~/shadow_cmd (Float64MultiArray, mode 'shadow' only: the filtered command that was not applied).
QoS: KEEP_LAST 10, reliable (``<input>_qos: best_effort`` for SensorDataQoS publishers: a reliable
  reader does not match them), volatile (``obstacles_durability: transient_local`` for a map published once).
Service: ~/enable (std_srvs/SetBool): false = pass the nominal through unfiltered, true = back to ``mode``.
``lifecycle: true``: a managed node instead (safety_filter_lifecycle.py), configured and activated by a
lifecycle manager; both share SafetyFilterBody.
Parameters that change at run time (``ros2 param set``, validated like at start-up, rejected with the
reason otherwise): LIVE_KEYS below; anything that changes the compiled step's shapes is refused.
All timing uses the node clock (use_sim_time works; nothing is published before the first /clock; a
jump of that clock drops the timed inputs until they arrive again: runtime.py).
Overload (``overload_policy: newest``): when nominal commands queue up faster than the filter answers,
only the newest queued one is answered; /diagnostics counts the others (nominal_dropped, and
nominal_dropped_now per answer) and reports nominal_rate_hz / answer_rate_hz over the last second.
"""
from __future__ import annotations

import sys

from rclpy.node import Node

from ..precision import configure_cpu_runtime, enable_x64
from .common import StartupError, spin_main
from .safety_filter_body import SafetyFilterBody
from .safety_filter_lifecycle import LifecycleSafetyFilterNode


class SafetyFilterNode(SafetyFilterBody, Node):
    """The plain node: configured, compiled and active from construction (StartupError otherwise)."""

    def __init__(self, **kwargs):
        super().__init__("safety_filter", **kwargs)      # parameters: declared by _declare (the schema)
        self._declare()
        self._load()
        self._open(self.create_publisher)


def _make_node():
    """SafetyFilterNode, or the managed node when the parameter ``lifecycle`` is true.

    rclpy gives the parameters only to a node: a short-lived probe node of the same name reads it.
    """
    from rclpy.parameter import Parameter

    probe = Node("safety_filter", automatically_declare_parameters_from_overrides=True,
                 start_parameter_services=False, enable_rosout=False)
    try:
        managed = probe.get_parameter_or("lifecycle", Parameter("lifecycle", value=False)).value
    finally:
        probe.destroy_node()
    if not isinstance(managed, bool):
        raise StartupError("safety_filter", f"lifecycle: must be true or false, got {managed!r}")
    if not managed:
        return SafetyFilterNode()
    return LifecycleSafetyFilterNode()


def main(args=None) -> int:
    configure_cpu_runtime()
    enable_x64()
    def choose(node):
        if getattr(node, "managed", False):   # rclpy's executor (safety_filter_lifecycle.py says why)
            return "single"
        node.defer_extras = node.cfg["executor"] == "lean"
        return node.cfg["executor"]

    return spin_main(_make_node, args, executor=choose)


if __name__ == "__main__":
    sys.exit(main())
