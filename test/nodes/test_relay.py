"""The command_relay node (the latency benchmark's baseline and its busy-wait control)."""
import time

import pytest

import rclpy

from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.nodes.relay import RelayNode  # noqa: E402


@pytest.mark.parametrize("busy_ms", [0.0, 30.0])
def test_relay_republishes_unchanged_after_the_emulated_compute(ctx, busy_ms):
    relay = RelayNode(context=ctx, parameter_overrides=[Parameter("emulate_compute_ms", value=busy_ms)])
    helper = rclpy.create_node("relay_test_helper", context=ctx)
    got = []
    helper.create_subscription(Float64MultiArray, "cmd", lambda m: got.append((time.perf_counter(), list(m.data))), 10)
    pub = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(relay)
    ex.add_node(helper)
    deadline = time.monotonic() + 10.0
    while pub.get_subscription_count() < 1 or relay.pub.get_subscription_count() < 1:
        assert time.monotonic() < deadline, "discovery timed out"
        ex.spin_once(timeout_sec=0.01)
    msg = Float64MultiArray(data=[0.25, -1.5])
    t_pub = time.perf_counter()
    pub.publish(msg)
    while not got:
        assert time.monotonic() < deadline, "no reply"
        ex.spin_once(timeout_sec=0.01)
    t_got, data = got[0]
    assert data == [0.25, -1.5]
    if busy_ms:
        assert (t_got - t_pub) * 1e3 >= busy_ms                 # the busy-wait ran before the republish
    else:
        assert relay.busy_s == 0.0                              # no busy-wait: published straight from the callback
    ex.shutdown()
    relay.destroy_node()
    helper.destroy_node()


@pytest.mark.parametrize("value", [-1.0, 5000.0])
def test_relay_rejects_a_bad_emulated_compute(ctx, value):
    with pytest.raises(ValueError, match="emulate_compute_ms"):
        RelayNode(context=ctx, parameter_overrides=[Parameter("emulate_compute_ms", value=value)])
