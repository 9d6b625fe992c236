"""A sample rclpy cannot convert (a publisher SIGKILLed while writing into the shared-memory transport:
test/launch/test_launch_faults.py once saw the filter die of it, RuntimeError "Unable to convert call
argument '0' to Python object" from ``take_message``) is skipped and counted; the node answers the next
nominal. The lean loop is checked with the real node, its take made to fail once; the executor loop of
the other nodes (``spin_skipping_unreadable``) with an executor whose spin_once raises."""
import time
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.nodes.common import UNREADABLE, spin_skipping_unreadable

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
X_FAR = np.array([-8.0, 3.0, 0.5, 0.0])
NS = "unreadable_test"
ERROR = RuntimeError(f"{UNREADABLE} '0' to Python object (#define PYBIND11_DETAILED_ERROR_MESSAGES ...)")


def test_lean_loop_skips_an_unreadable_nominal_and_answers_the_next(ros_isolation):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from sensor_msgs.msg import JointState
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.lean_spin import LeanSpinner
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.ros import conversions as conv

    rclpy.init()
    node = helper = spinner = None
    ex = SingleThreadedExecutor()
    try:
        node = SafetyFilterNode(parameter_overrides=overrides_from_file(DI_CONFIG, "safety_filter") + [
            Parameter("nominal_timeout", value=0.0), Parameter("state_timeout", value=0.0)], namespace=NS)
        node.defer_extras = True
        helper = rclpy.create_node("unreadable_helper", namespace=NS)
        cmds, diags = [], []
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: cmds.append(list(m.data)), 10)
        helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
            {kv.key: kv.value for kv in s.values} for s in m.status if NS in s.hardware_id), 10)
        pub_state = helper.create_publisher(JointState, "state", 10)
        pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        ex.add_node(helper)
        spinner = LeanSpinner(node, node.lean_policy)
        real_take, failed = spinner._take, []

        def take(sub, handle):
            if sub.topic_name.endswith("nominal_cmd") and not failed:
                real_take(sub, handle)          # the sample is consumed, as in the real failure
                failed.append(1)
                raise ERROR
            return real_take(sub, handle)

        spinner._take = take

        def until(cond, what):
            deadline = time.monotonic() + 20.0
            while not cond():
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                spinner.spin_once(int(0.02e9))
                if node.lean_pending():
                    node.lean_idle()
                ex.spin_once(timeout_sec=0.01)

        until(lambda: pub_nom.get_subscription_count() and pub_state.get_subscription_count()
              and node.pub_cmd.get_subscription_count(), "discovery")
        pub_state.publish(conv.joint_state_from_state(X_FAR, node.state_names, None))
        until(lambda: node.runtime.inputs["state"].value is not None, "state")
        pub_nom.publish(conv.command_to_msg([0.1, 0.0]))
        until(lambda: failed, "the failing take")
        pub_nom.publish(conv.command_to_msg([0.2, 0.0]))
        until(lambda: cmds and any(d.get("cmd", "n/a") != "n/a" for d in diags), "the next answer")
        assert cmds == [[0.2, 0.0]], cmds          # the unreadable one gave nothing, the next one an answer
        assert spinner.take_errors == 1
        assert [d for d in diags if d.get("cmd", "n/a") != "n/a"][-1]["messages_unreadable"] == "1"
    finally:
        if spinner is not None:
            spinner.destroy()
        ex.shutdown(timeout_sec=1.0)
        for n in (helper, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()


class _FakeExecutor:
    """spin_once raises the given errors in turn, then the context ends."""

    def __init__(self, errors):
        self.errors, self.calls = list(errors), 0
        self.context = self

    def ok(self):
        return self.calls < 5

    def spin_once(self, timeout_sec=None):
        self.calls += 1
        if self.errors:
            raise self.errors.pop(0)


class _Logger:
    def __init__(self):
        self.lines = []

    def error(self, text, **kw):
        self.lines.append(text)


class _Node:
    def __init__(self):
        self.logger = _Logger()

    def get_logger(self):
        return self.logger


def test_executor_loop_skips_unreadable_messages_only():
    ex, node = _FakeExecutor([ERROR, ERROR]), _Node()
    spin_skipping_unreadable(ex, node)
    assert ex.calls == 5 and len(node.logger.lines) == 2 and "unreadable" in node.logger.lines[0]
    with pytest.raises(RuntimeError, match="a bug"):
        spin_skipping_unreadable(_FakeExecutor([RuntimeError("a bug")]), _Node())



class _ShutDownDuringWait(_FakeExecutor):
    """The context is shut down (SIGINT) while spin_once builds its wait set: rclpy raises RCLError."""

    def ok(self):
        return self.calls == 0

    def spin_once(self, timeout_sec=None):
        self.calls += 1
        raise RuntimeError("failed to initialize wait set: the given context is not valid, either rcl_init() "
                           "was not called or rcl_shutdown() was called.")


def test_a_shutdown_during_the_wait_ends_the_loop_without_an_error():
    ex, node = _ShutDownDuringWait([]), _Node()
    spin_skipping_unreadable(ex, node)                 # returns: the node exits 0, not with a traceback
    assert ex.calls == 1 and node.logger.lines == []
