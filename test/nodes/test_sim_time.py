"""use_sim_time: the filter node publishes nothing before the first /clock and, after it, answers a later
nominal (exactly one cmd: that nominal's answer, the core step on the same inputs)."""
import time
from pathlib import Path

import numpy as np

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rosgraph_msgs.msg import Clock  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NS = "simtime_test"
U_NOM = np.array([0.5, 0.0])
U_MARKER = np.array([0.3, -0.2])


def test_nothing_before_first_clock_then_normal(ros_isolation, di_shipped):
    rclpy.init()
    node = helper = ex = None
    try:
        params = [p for p in overrides_from_file(DI_CONFIG, "safety_filter")
                  if p.name not in ("state_timeout", "nominal_timeout")]
        params += [Parameter("use_sim_time", value=True), Parameter("state_timeout", value=0.5),
                   Parameter("nominal_timeout", value=0.0), Parameter("status_period", value=0.1)]
        node = SafetyFilterNode(parameter_overrides=params, namespace=NS)
        helper = rclpy.create_node("sim_time_test_helper", namespace=NS)
        pub_clock = helper.create_publisher(Clock, "/clock", 10)
        pub_state = helper.create_publisher(JointState, "state", 10)
        pub_obs = helper.create_publisher(PointCloud2, "obstacles", 10)
        pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        cmds, diags = [], []
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: cmds.append(np.array(m.data)), 50)
        helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
            s for s in m.status if NS in s.hardware_id), 50)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        ex.add_node(helper)

        def spin_for(seconds):
            end = time.monotonic() + seconds
            while time.monotonic() < end:
                ex.spin_once(timeout_sec=0.02)

        deadline = time.monotonic() + 10.0
        while not (pub_nom.get_subscription_count() >= 1 and pub_state.get_subscription_count() >= 1
                   and node.pub_cmd.get_subscription_count() >= 1 and pub_clock.get_subscription_count() >= 1):
            assert time.monotonic() < deadline, "discovery"
            ex.spin_once(timeout_sec=0.02)

        x = np.array([-5.0, 0.2, 1.5, 0.0])

        obstacle = np.array([[0, 0, 0, 0, 0, 0, 1.0]])

        def send_inputs():
            pub_state.publish(conv.joint_state_from_state(x, ["px", "py", "vx", "vy"], None))
            pub_obs.publish(conv.obstacles_to_cloud(obstacle, "map", None))
            pub_nom.publish(conv.command_to_msg(U_NOM))

        for _ in range(10):                     # 1 s of wall time, no /clock yet
            send_inputs()
            spin_for(0.1)
        assert cmds == [] and diags == [], (len(cmds), len(diags))

        clock = Clock()
        clock.clock = conv.to_time_msg(5_000_000_000)   # t = 5 s
        pub_clock.publish(clock)
        deadline = time.monotonic() + 10.0
        while node.get_clock().now().nanoseconds == 0:
            assert time.monotonic() < deadline, "the node never saw /clock"
            ex.spin_once(timeout_sec=0.02)
        # Positive check: after /clock, a nominal with another value (the marker) gets exactly one cmd, its
        # own answer (none of the ten nominals sent before /clock is answered late), and diagnostics.
        assert cmds == []
        rt = node.runtime
        pub_state.publish(conv.joint_state_from_state(x, ["px", "py", "vx", "vy"], None))
        pub_obs.publish(conv.obstacles_to_cloud(obstacle, "map", None))
        deadline = time.monotonic() + 10.0
        while rt.inputs["state"].stamp is None or rt.inputs["obstacles"].stamp is None:
            assert time.monotonic() < deadline, "the inputs sent after /clock were not taken"
            ex.spin_once(timeout_sec=0.02)
        pub_nom.publish(conv.command_to_msg(U_MARKER))
        deadline = time.monotonic() + 10.0
        while not cmds or not any(kv.key == "selected_policy" and kv.value != "n/a" for d in diags for kv in d.values):
            assert time.monotonic() < deadline, "no command after /clock"
            pub_clock.publish(clock)
            ex.spin_once(timeout_sec=0.02)
        spin_for(0.6)
        assert len(cmds) == 1, cmds
        u_ref = di_shipped.step(x, make_snapshot(obstacle, 1.0, di_shipped.spec.max_obstacles), U_MARKER)[0]
        u_first = di_shipped.step(x, make_snapshot(obstacle, 1.0, di_shipped.spec.max_obstacles), U_NOM)[0]
        assert np.linalg.norm(u_ref - u_first) > 1e-3          # the marker's answer is not the earlier one's
        np.testing.assert_allclose(cmds[0], u_ref, rtol=0, atol=1e-12)
        codes = [int(kv.value) for d in diags for kv in d.values if kv.key == "status_code"]
        assert 0 in codes
    finally:
        if ex is not None:
            ex.shutdown(timeout_sec=1.0)
        for n in (helper, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()
