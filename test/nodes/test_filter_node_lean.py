"""The real SafetyFilterNode spun by its lean loop (nodes/lean_spin.py), as ``safety_filter`` runs it
with ``executor: lean`` (main() sets ``defer_extras``): the command is the core step, the state that
arrived in the same wake-up as a nominal is applied first (only the newest one), and the diagnostics
are published after the command, when no input is waiting.

One wake-up is made deterministic by queueing its messages before the loop looks: within one rclpy
Context the middleware hands a published message to the subscription's queue before publish()
returns (checked below by waiting on the queues themselves), so the test never races the loop.
"""
import array
import threading
import time
from pathlib import Path

import numpy as np
import rclpy
from diagnostic_msgs.msg import DiagnosticArray
from rclpy.executors import SingleThreadedExecutor
from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.nodes.common import overrides_from_file
from plcbf_ros.nodes.lean_spin import LeanSpinner
from plcbf_ros.nodes.safety_filter import SafetyFilterNode
from plcbf_ros.ros import conversions as conv

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_OLD = np.array([-5.0, 0.2, 1.5, 0.0])       # the state the node holds before the wake-up
X_SKIPPED = np.array([-4.0, -0.4, 1.2, 0.1])  # queued, then overtaken
X_NEW = np.array([-4.5, 0.6, 1.2, 0.0])       # the newest queued state
U_NOM = np.array([0.5, 0.0])
FQN = "/lean/safety_filter"
HANG_S = 30.0                                 # bounds a hang only


def _wait_queued(context, subs):
    """Until every subscription in ``subs`` has a message waiting (nothing is taken)."""
    ws = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)
    deadline = time.monotonic() + HANG_S
    while True:
        ws.clear_entities()
        for s in subs:
            ws.add_subscription(s.handle)
        ws.wait(100_000_000)
        ready = ws.get_ready_entities("subscription")
        if all(s.handle.pointer in ready for s in subs):
            return
        assert time.monotonic() < deadline, "messages never reached the filter's queues"
        time.sleep(0.001)


def _core(di, x):
    return di.step(x, make_snapshot(OBSTACLE, 1.0, di.spec.max_obstacles), U_NOM)


def test_lean_loop_filters_with_the_newest_state_first_and_defers_the_diagnostics(ctx, di_shipped):
    node = SafetyFilterNode(context=ctx, namespace="lean", parameter_overrides=[
        p for p in overrides_from_file(DI_CONFIG, "safety_filter") if p.name not in ("state_timeout", "nominal_timeout")
    ] + [Parameter("state_timeout", value=60.0), Parameter("nominal_timeout", value=0.0)])
    node.defer_extras = True                      # what main() does for executor 'lean'
    helper = rclpy.create_node("lean_filter_helper", namespace="lean", context=ctx)
    ex = SingleThreadedExecutor(context=ctx)
    ex.add_node(helper)
    cmds, diags = [], []
    helper.create_subscription(Float64MultiArray, "cmd", lambda m: cmds.append(np.array(m.data)), 50)
    helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
        s for s in m.status if s.hardware_id == FQN and any(kv.key == "cmd" and kv.value != "n/a" for kv in s.values)), 50)
    pub_state = helper.create_publisher(JointState, "state", 10)
    pub_obs = helper.create_publisher(PointCloud2, "obstacles", 10)
    pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
    subs = {s.topic_name.rsplit("/", 1)[-1]: s for s in node.lean_policy}
    states_taken = []
    on_state = subs["state"].callback
    subs["state"].callback = lambda msg: (states_taken.append(list(msg.position)), on_state(msg))
    spinner = LeanSpinner(node, node.lean_policy)

    def spin_helper_until(cond, what):
        deadline = time.monotonic() + HANG_S
        while not cond():
            assert time.monotonic() < deadline, f"timed out waiting for {what}"
            ex.spin_once(timeout_sec=0.01)

    thread = None
    try:
        spin_helper_until(lambda: pub_state.get_subscription_count() and pub_obs.get_subscription_count()
                          and pub_nom.get_subscription_count() and node.pub_cmd.get_subscription_count()
                          and node.pub_diag.get_subscription_count(), "discovery")
        pub_state.publish(conv.joint_state_from_state(X_OLD, NAMES, None))
        pub_obs.publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
        _wait_queued(ctx, [subs["state"], subs["obstacles"]])
        assert spinner.spin_once(int(1e9))
        np.testing.assert_array_equal(node.runtime.inputs["state"].value, X_OLD)

        # one wake-up: a nominal queued BEFORE two states
        msg = Float64MultiArray()
        msg.data = array.array("d", U_NOM)
        pub_nom.publish(msg)
        pub_state.publish(conv.joint_state_from_state(X_SKIPPED, NAMES, None))
        pub_state.publish(conv.joint_state_from_state(X_NEW, NAMES, None))
        _wait_queued(ctx, [subs["nominal_cmd"], subs["state"]])
        states_taken.clear()
        assert spinner.spin_once(int(1e9))
        assert states_taken == [list(X_NEW)]                       # newest only, X_SKIPPED never applied
        u_new, u_old = _core(di_shipped, X_NEW)[0], _core(di_shipped, X_OLD)[0]
        assert np.linalg.norm(u_new - u_old) > 1e-3 and np.linalg.norm(u_new - _core(di_shipped, X_SKIPPED)[0]) > 1e-3
        spin_helper_until(lambda: cmds, "cmd")
        np.testing.assert_allclose(cmds[0], u_new, rtol=0, atol=1e-12)   # filtered against X_NEW
        # the command is out; its diagnostics wait for an idle loop
        assert node.lean_pending() and diags == []

        thread = threading.Thread(target=spinner.spin, daemon=True)
        thread.start()
        spin_helper_until(lambda: diags, "the deferred diagnostics")
        v = {kv.key: kv.value for kv in diags[0].values}
        assert v["cmd"] == ",".join(repr(float(c)) for c in u_new) and v["status_code"] == "0"
        assert v["selected_policy"] == di_shipped.policy_names[int(_core(di_shipped, X_NEW)[1].selected)]
        assert float(v["node_latency_ms"]) >= float(v["solve_time_ms"]) > 0

        # and the running loop answers the next command the same way
        pub_state.publish(conv.joint_state_from_state(X_OLD, NAMES, None))
        spin_helper_until(lambda: node.runtime.inputs["state"].value is not None
                          and np.array_equal(node.runtime.inputs["state"].value, X_OLD), "state taken by the loop")
        pub_nom.publish(msg)
        spin_helper_until(lambda: len(cmds) == 2 and len(diags) == 2, "second cmd and diagnostics")
        np.testing.assert_allclose(cmds[1], u_old, rtol=0, atol=1e-12)
        assert not node.lean_pending()
    finally:
        rclpy.shutdown(context=ctx)
        if thread is not None:
            thread.join(5.0)
            assert not thread.is_alive(), "spin() did not return after the context was shut down"
        ex.shutdown(timeout_sec=1.0)
        helper.destroy_node()
        node.destroy_node()
