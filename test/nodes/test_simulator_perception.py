"""The simulator node under a perception file: state is the truth of 2 steps ago (latency 0.1 s) plus a
bounded error on px only, stamped when it was measured; the truth goes out on ~/true_state."""
import time

import numpy as np
import pytest

import rclpy

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.nodes.common import StartupError  # noqa: E402
from plcbf_ros.nodes.simulator import SimulatorNode  # noqa: E402

NS = "sim_perception_test"
BOUND = 0.1


def _stamp(msg):
    return msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec


@pytest.fixture
def perception_file(tmp_path):
    f = tmp_path / "perception.yaml"
    f.write_text(f"perception: {{noise: uniform, state_noise: {{px: {BOUND}}}, latency: 0.1}}\n"
                 "robust: {position_error_bound: 0.1}\n")
    return f


def test_perceived_state_is_late_and_noisy_and_the_truth_is_published(ros_isolation, perception_file):
    rclpy.init()
    node = helper = ex = None
    try:
        node = SimulatorNode(parameter_overrides=[
            Parameter("scenario", value="double_integrator"), Parameter("perception_file", value=str(perception_file)),
            Parameter("rate_factor", value=4.0), Parameter("max_steps", value=10000),
            Parameter("publish_clock", value=False)], namespace=NS)
        helper = rclpy.create_node("sim_perception_helper", namespace=NS)
        seen, truth, log = [], [], []       # log: arrival order, ("s" | "t", index)
        helper.create_subscription(JointState, "state", lambda m: (log.append(("s", len(seen))), seen.append(m)), 200)
        helper.create_subscription(JointState, "simulator/true_state",
                                   lambda m: (log.append(("t", len(truth))), truth.append(m)), 200)
        pub_cmd = helper.create_publisher(Float64MultiArray, "cmd", 10)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        ex.add_node(helper)
        deadline = time.monotonic() + 10.0
        while pub_cmd.get_subscription_count() < 1 or len(truth) < 1:
            assert time.monotonic() < deadline, "discovery"
            ex.spin_once(timeout_sec=0.02)
        seen.clear()
        truth.clear()
        log.clear()
        end = time.monotonic() + 2.0
        while time.monotonic() < end:             # accelerate along +x and +y: the state changes every step
            pub_cmd.publish(Float64MultiArray(data=[0.4, 0.3]))
            ex.spin_once(timeout_sec=0.01)
        by_stamp = {_stamp(m): (i, m) for i, m in enumerate(truth)}
        paired = [(by_stamp[_stamp(m)], m) for m in seen if _stamp(m) in by_stamp]
        assert len(paired) > 20
        moved, errors = 0, []
        for (i, tm), m in paired:
            x_hat, x_true = np.array(m.position), np.array(tm.position)
            later = [t for t in truth if _stamp(t) > _stamp(tm)]
            np.testing.assert_array_equal(x_hat[1:], x_true[1:])                  # py, vx, vy: exact
            assert abs(x_hat[0] - x_true[0]) <= BOUND                             # px: within the bound
            errors.append(x_hat[0] - x_true[0])
            moved += bool(later) and not np.array_equal(later[0].position, tm.position)
        # 2 ticks late: tick k publishes truth k and the state measured at tick k - 2, so the newest truth
        # received before a state message is 2 past its own if the executor takes truth k first, 1 if it takes
        # the state first (the same order every tick); without latency it would be 0 or -1
        pair_of = {k: by_stamp[_stamp(m)][0] for k, m in enumerate(seen) if _stamp(m) in by_stamp}
        newest, lags = -1, []
        for kind, k in log:
            if kind == "t":
                newest = k
            elif k in pair_of and newest >= 0:
                lags.append(newest - pair_of[k])
        assert set(lags) in ({1}, {2}) and len(lags) > 20
        assert moved > 10 and np.std(errors) > 0.2 * BOUND                         # noisy and late, not a copy
    finally:
        for nd in (node, helper):
            if nd is not None:
                nd.destroy_node()
        if ex is not None:
            ex.shutdown()
        rclpy.try_shutdown()


def test_a_bad_perception_file_stops_the_start_with_its_name(ros_isolation, tmp_path):
    bad = tmp_path / "bad.yaml"
    bad.write_text("perception: {state_noise: {speed: 0.1}}\n")
    rclpy.init()
    try:
        for value, match in ((str(bad), "unknown state"), (str(tmp_path / "none.yaml"), "no such file")):
            with pytest.raises(StartupError, match=match):
                SimulatorNode(parameter_overrides=[Parameter("scenario", value="double_integrator"),
                                                   Parameter("perception_file", value=value)], namespace=NS)
    finally:
        rclpy.try_shutdown()
