"""Overload policy (issue 15.1): nominal commands queued faster than the filter answers.

``overload_policy: newest`` (default): only the newest queued nominal is answered, the skipped ones are
counted in /diagnostics (nominal_dropped, nominal_dropped_now); no command is ever answered after a
newer one. ``every``: each queued nominal is answered, in order. The node is not spun while the
nominals are queued, so the queue is real; both the lean loop (the node's default) and rclpy's executor
are checked. Far from the obstacle the filter returns the nominal unchanged, so every answer says which
nominal it answered.
"""
import time
from pathlib import Path

import numpy as np
import pytest

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
X_FAR = np.array([-8.0, 3.0, 0.5, 0.0])
QUEUED = {"newest": 40,   # beyond the middleware's default depth of 10: the node's deep queue keeps and counts all
          "every": 8}     # below 'every''s depth (10)
NS = "overload_test"


def _run(policy: str, loop: str):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.executors import SingleThreadedExecutor
    from rclpy.parameter import Parameter
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.lean_spin import LeanSpinner
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.ros import conversions as conv
    from sensor_msgs.msg import JointState

    rclpy.init()
    node = helper = spinner = None
    ex_node, ex_helper = SingleThreadedExecutor(), SingleThreadedExecutor()
    try:
        params = overrides_from_file(DI_CONFIG, "safety_filter") + [
            Parameter("overload_policy", value=policy), Parameter("nominal_timeout", value=0.0),
            Parameter("state_timeout", value=0.0)]
        node = SafetyFilterNode(parameter_overrides=params, namespace=NS)
        helper = rclpy.create_node("overload_helper", namespace=NS)
        answers, diags, seen = [], [], []
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: answers.append(float(m.data[0])), 100)
        helper.create_subscription(Float64MultiArray, "nominal_cmd", lambda m: seen.append(1), 100)
        helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
            {kv.key: kv.value for kv in s.values} for s in m.status if NS in s.hardware_id), 100)
        pub_state = helper.create_publisher(JointState, "state", 10)
        pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 100)
        ex_helper.add_node(helper)
        if loop == "lean":
            spinner = LeanSpinner(node, node.lean_policy)
            node.defer_extras = True

            def spin_node():     # one wake-up, then the deferred diagnostics (LeanSpinner.spin does both)
                spinner.spin_once(int(0.02e9))
                if node.lean_pending():
                    node.lean_idle()
        else:
            ex_node.add_node(node)
            spin_node = lambda: ex_node.spin_once(timeout_sec=0.02)     # noqa: E731

        def until(cond, what, spin_filter=True, wait_s=20.0):
            deadline = time.monotonic() + wait_s
            while not cond():
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                ex_helper.spin_once(timeout_sec=0.01)
                if spin_filter:
                    spin_node()

        until(lambda: pub_nom.get_subscription_count() >= 2 and pub_state.get_subscription_count() >= 1
              and node.pub_cmd.get_subscription_count() >= 1, "discovery")
        pub_state.publish(conv.joint_state_from_state(X_FAR, node.state_names, None))
        until(lambda: node.runtime.inputs["state"].value is not None, "state")
        # Queue QUEUED nominals while the filter does not spin; the helper's own copy tells they are out.
        for i in range(QUEUED[policy]):
            pub_nom.publish(conv.command_to_msg([0.01 * (i + 1), 0.0]))
        until(lambda: len(seen) == QUEUED[policy], "the nominals on the wire", spin_filter=False)
        time.sleep(0.5)          # the same delivery reaches the filter's reader (a bound, not a timing assert)
        answered = lambda: sum(d.get("cmd", "n/a") != "n/a" for d in diags)                # noqa: E731
        until(lambda: answers and answers[-1] == pytest.approx(0.01 * QUEUED[policy]) and answered() == len(answers),
              "the newest nominal's answer")
        for _ in range(20):      # anything still in flight
            spin_node()
            ex_helper.spin_once(timeout_sec=0.01)
        return answers, [d for d in diags if d.get("cmd", "n/a") != "n/a"]
    finally:
        if spinner is not None:
            spinner.destroy()
        for ex in (ex_node, ex_helper):
            ex.shutdown(timeout_sec=1.0)
        for n in (helper, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()


@pytest.mark.parametrize("loop", ["lean", "executor"])
def test_newest_answers_the_newest_and_counts_the_rest(ros_isolation, loop):
    answers, diags = _run("newest", loop)
    n = QUEUED["newest"]
    values = [round(a / 0.01) for a in answers]
    assert values == sorted(set(values)), f"an older nominal was answered after a newer one: {values}"
    assert values[-1] == n
    dropped = int(diags[-1]["nominal_dropped"])
    assert len(values) + dropped == n, (values, dropped)     # every nominal answered or counted
    assert dropped >= 1 and len(values) < n                  # the queue was collapsed
    assert sum(int(d["nominal_dropped_now"]) for d in diags) == dropped
    assert int(diags[-1]["nominal_received"]) == n
    assert float(diags[-1]["nominal_rate_hz"]) >= float(diags[-1]["answer_rate_hz"]) > 0
    # every nominal waited >= 0.5 s unspun (control_period 0.05 s): each one, answered or skipped, missed its
    # deadline, measured from its DDS source timestamp (a callback-entry clock would see none of it)
    assert int(diags[-1]["deadline_misses"]) == n, diags[-1]
    assert diags[0]["deadline_met"] == "False" and float(diags[0]["answer_age_ms"]) >= 500.0


@pytest.mark.parametrize("loop", ["lean", "executor"])
def test_every_answers_each_in_order(ros_isolation, loop):
    answers, diags = _run("every", loop)
    assert [round(a / 0.01) for a in answers] == list(range(1, QUEUED["every"] + 1))
    assert int(diags[-1]["nominal_dropped"]) == 0
    assert int(diags[-1]["deadline_misses"]) == QUEUED["every"]          # each answered >= 0.5 s late
