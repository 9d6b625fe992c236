"""Rollout markers and the selected rollout are published in the state message's frame (issue 13.1):
``frame_id`` is used only while the state names no frame. Node time is sim time, so the marker rate
limit is the node's own clock."""
from pathlib import Path

import numpy as np

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NS = "marker_frame_test"


def test_markers_follow_the_state_frame(ros_isolation):
    import rclpy
    from nav_msgs.msg import Path as PathMsg
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray
    from visualization_msgs.msg import MarkerArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.ros import conversions as conv
    from ros_helpers import spun_nodes

    markers, paths = [], []

    def make():
        params = overrides_from_file(DI_CONFIG, "safety_filter") + [
            Parameter("use_sim_time", value=True), Parameter("frame_id", value="fallback_frame"),
            Parameter("sensing_range", value=3.0), Parameter("state_timeout", value=0.0),
            Parameter("nominal_timeout", value=0.0)]
        node = SafetyFilterNode(parameter_overrides=params, namespace=NS)
        yield node
        helper = rclpy.create_node("marker_frame_helper", namespace=NS)
        helper.create_subscription(MarkerArray, "safety_filter/rollouts", markers.append, 10)
        helper.create_subscription(PathMsg, "safety_filter/selected_rollout", paths.append, 10)
        yield helper

    with spun_nodes(make, wait_s=20.0) as ((node, helper), spin_until):
        pub_clock = helper.create_publisher(Clock, "/clock", 10)
        pub_state = helper.create_publisher(JointState, "state", 10)
        pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        spin_until(lambda: pub_nom.get_subscription_count() and pub_state.get_subscription_count()
                   and pub_clock.get_subscription_count() and node.pub_markers.get_subscription_count()
                   and node.pub_path.get_subscription_count(), "discovery")
        x = np.array([-5.0, 0.2, 1.5, 0.0])
        for k, frame in enumerate(["odom", "", "base_world"]):
            t = 10.0 + k                      # 1 s of sim time apart: beyond rollout_marker_period
            pub_clock.publish(Clock(clock=conv.to_time_msg(int(t * 1e9))))
            spin_until(lambda: node.get_clock().now().nanoseconds == int(t * 1e9), "sim time")
            pub_state.publish(conv.joint_state_from_state(x, node.state_names, None, frame_id=frame))
            spin_until(lambda: node.runtime.inputs["state"].stamp == t, "state")
            n = len(markers)
            pub_nom.publish(conv.command_to_msg([0.5, 0.0]))
            spin_until(lambda: len(markers) > n and len(paths) > n, "markers")
            want = frame or "fallback_frame"
            assert {m.header.frame_id for m in markers[-1].markers} == {want}
            disk = next(m for m in markers[-1].markers if m.ns == "sensing")
            pts = np.array([(q.x, q.y) for q in disk.points])
            np.testing.assert_allclose(np.hypot(*(pts - x[:2]).T), 3.0, atol=1e-6)   # sensing_range around the robot
            assert paths[-1].header.frame_id == want
