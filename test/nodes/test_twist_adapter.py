"""Twist <-> unicycle input conversions, and the twist_adapter node in front of a real safety_filter node.

The closed test: a planner's Twist goes through the adapter and the filter (unicycle model, an
obstacle on the robot's heading) and comes back as the base's Twist; far from the obstacle the
command is the planner's, near it the forward speed is cut to what the stop policy's rollout allows
(checked against the kinematics: the filtered speed keeps the one-step clearance condition).
"""
from pathlib import Path

import numpy as np
import pytest

import rclpy

from builtin_interfaces.msg import Time  # noqa: E402
from geometry_msgs.msg import Twist, TwistStamped  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402

from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.ros.conversions import MessageError  # noqa: E402
from plcbf_ros.ros.twist import input_from_twist, twist_from_input  # noqa: E402
from ros_helpers import spun_nodes  # noqa: E402

CONFIG = Path(__file__).resolve().parents[2] / "config" / "unicycle.yaml"
WAIT_S = 15.0


def _twist(v=0.0, w=0.0, **other):
    t = Twist()
    t.linear.x, t.angular.z = v, w
    for name, value in other.items():
        part, axis = name.split("_")
        setattr(getattr(t, part), axis, value)
    return t


def test_twist_round_trip_and_dropped_components():
    tin = input_from_twist(_twist(0.7, -0.2))
    np.testing.assert_array_equal(tin.u, [0.7, -0.2])
    assert tin.dropped == () and tin.stamp is None
    assert input_from_twist(_twist(0.1, 0.0, linear_y=0.3, angular_x=1.0)).dropped == ("linear.y", "angular.x")
    out = twist_from_input([0.25, 1.5], stamped=False)
    assert (out.linear.x, out.angular.z, out.linear.y) == (0.25, 1.5, 0.0)


def test_stamped_twist_keeps_stamp_and_frame():
    msg = TwistStamped()
    msg.header.stamp = Time(sec=12, nanosec=345)
    msg.header.frame_id = "base_footprint"
    msg.twist = _twist(0.5, 0.1)
    tin = input_from_twist(msg)
    out = twist_from_input(tin.u, True, tin.stamp, tin.frame_id)
    assert (out.header.stamp.sec, out.header.stamp.nanosec, out.header.frame_id) == (12, 345, "base_footprint")
    assert (out.twist.linear.x, out.twist.angular.z) == (0.5, 0.1)


def test_non_finite_and_bad_size_are_errors():
    with pytest.raises(MessageError, match="non-finite angular.z"):
        input_from_twist(_twist(0.5, float("nan")))
    with pytest.raises(MessageError, match="expected 2"):
        twist_from_input([0.1, 0.2, 0.3], stamped=False)


@pytest.fixture(scope="module")
def loop(ros_isolation):
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.nodes.twist_adapter import TwistAdapterNode

    def make():
        params = [p for p in overrides_from_file(CONFIG, "safety_filter")
                  if p.name not in ("nominal_timeout", "state_timeout")]
        # a long state_timeout: the answer must not depend on how fast this machine gets to the nominal
        yield SafetyFilterNode(parameter_overrides=params + [Parameter("nominal_timeout", value=0.0),
                                                             Parameter("state_timeout", value=60.0)])
        yield TwistAdapterNode(parameter_overrides=[Parameter("stamped", value=True)])
        yield rclpy.create_node("twist_adapter_test")

    with spun_nodes(make, WAIT_S) as (nodes, spin_until):
        helper = nodes[2]
        pubs = {"state": helper.create_publisher(JointState, "state", 10),
                "obstacles": helper.create_publisher(PointCloud2, "obstacles", 10),
                "nominal": helper.create_publisher(TwistStamped, "cmd_vel_nominal", 10)}
        out = []
        helper.create_subscription(TwistStamped, "cmd_vel", out.append, 50)
        spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                   and nodes[1].pub_cmd_vel.get_subscription_count() >= 1
                   and nodes[0].pub_cmd.get_subscription_count() >= 1, "discovery")
        yield nodes[0], pubs, out, spin_until


def _command(loop, x, obstacle, v, w, sec):
    filt, pubs, out, spin_until = loop
    rt = filt.runtime
    stamp0 = rt.inputs["state"].stamp
    pubs["state"].publish(conv.joint_state_from_state(x, ["px", "py", "yaw"], None))
    spin_until(lambda: rt.inputs["state"].stamp != stamp0, "state")
    stamp0 = rt.inputs["obstacles"].stamp
    pubs["obstacles"].publish(conv.obstacles_to_cloud(obstacle, "map", None))
    spin_until(lambda: rt.inputs["obstacles"].stamp != stamp0, "obstacles")
    msg = TwistStamped()
    msg.header.stamp = Time(sec=sec, nanosec=7)
    msg.header.frame_id = "base_link"
    msg.twist = _twist(v, w)
    n = len(out)
    pubs["nominal"].publish(msg)
    spin_until(lambda: len(out) > n, "cmd_vel")
    return out[-1]


def test_adapter_forwards_a_safe_twist_unchanged_and_keeps_its_stamp(loop):
    far = np.array([[20.0, 5.0, 0, 0, 0, 0, 0.5]])
    res = _command(loop, np.array([0.0, 0.0, 0.0]), far, 0.8, 0.2, 41)
    assert (res.header.stamp.sec, res.header.stamp.nanosec, res.header.frame_id) == (41, 7, "base_link")
    assert res.twist.linear.x == pytest.approx(0.8, abs=1e-9)
    assert res.twist.angular.z == pytest.approx(0.2, abs=1e-9)


def test_adapter_returns_the_filtered_twist_near_an_obstacle(loop):
    filt = loop[0]
    R = 0.5 + float(np.asarray(filt.runtime.filter.params.constraints.robot_radius))
    gap = 0.05                                         # surface clearance straight ahead
    obstacle = np.array([[R + gap, 0.0, 0, 0, 0, 0, 0.5]])
    res = _command(loop, np.array([0.0, 0.0, 0.0]), obstacle, 1.0, 0.0, 42)
    v = res.twist.linear.x
    dt, alpha = 0.05, 2.0
    assert v < 1.0 - 1e-3                              # the filter intervened
    # the discrete CBF condition along the heading: gap - v dt >= (1 - alpha dt) gap
    assert gap - v * dt >= (1.0 - alpha * dt) * gap - 1e-6
    assert res.header.stamp.sec == 42
