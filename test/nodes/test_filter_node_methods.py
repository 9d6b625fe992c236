"""Every safety-filter method through the in-process safety_filter node, chosen by name.

One node per method (its JIT warm-up is most of the cost), in its own namespace and rclpy Context,
on the double integrator: state, obstacles and one nominal command outside the input box go in;
one finite command inside the box and a /diagnostics status whose ``method`` is that name come out.
"""
import array
import time
from pathlib import Path

import numpy as np
import pytest

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
STATE_NAMES = ["px", "py", "vx", "vy"]
X = np.array([-4.0, 0.2, 1.2, 0.0])                          # heading at the obstacle
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
U_NOM = np.array([2.0, -1.0])                                # outside the box |u_i| <= 0.5
A_MAX = 0.5
WAIT_S = 10.0

METHOD_PARAMS = {
    "pl_cbf": {},
    "pcbf": {"backup_policy": "stop"},
    "mps": {"backup_policy": "stop"},
    "gatekeeper": {"backup_policy": "stop", "nominal_policy": "nominal"},
    "backup_cbf": {"backup_policy": "stop"},
    "mi_mpc": {},
}


def _overrides(method):
    changes = {"method": method, **METHOD_PARAMS[method], "state_timeout": 5.0, "nominal_timeout": 0.0}
    base = [p for p in overrides_from_file(DI_CONFIG, "safety_filter") if p.name not in changes]
    return base + [Parameter(k, value=v) for k, v in changes.items()]


def _spin_until(ex, cond, what):
    deadline = time.monotonic() + WAIT_S
    while not cond():
        if time.monotonic() > deadline:
            raise AssertionError(f"timed out after {WAIT_S} s waiting for {what}")
        ex.spin_once(timeout_sec=0.02)


def _values(st):
    return {kv.key: kv.value for kv in st.values}


@pytest.mark.parametrize("method", list(METHOD_PARAMS))
def test_method_by_name_through_node(ctx, method):
    ns = f"/methods_{method}"
    node = helper = ex = None
    try:
        node = SafetyFilterNode(namespace=ns, context=ctx, parameter_overrides=_overrides(method))
        assert node.filter.method == method
        helper = rclpy.create_node("methods_test_helper", namespace=ns, context=ctx)
        ex = SingleThreadedExecutor(context=ctx)
        ex.add_node(node)
        ex.add_node(helper)
        pub_state = helper.create_publisher(JointState, "state", 10)
        pub_obs = helper.create_publisher(PointCloud2, "obstacles", 10)
        pub_nom = helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        cmds, diags = [], []
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: cmds.append(np.array(m.data)), 10)

        def on_diag(msg):
            diags.extend(st for st in msg.status if st.hardware_id == node.get_fully_qualified_name())

        helper.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 50)
        _spin_until(ex, lambda: all(p.get_subscription_count() >= 1 for p in (pub_state, pub_obs, pub_nom))
                    and node.pub_cmd.get_subscription_count() >= 1 and node.pub_diag.get_subscription_count() >= 1,
                    "discovery")

        inputs = node.runtime.inputs
        pub_state.publish(conv.joint_state_from_state(X, STATE_NAMES, None))
        pub_obs.publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
        _spin_until(ex, lambda: inputs["state"].value is not None and inputs["obstacles"].value is not None,
                    "state and obstacles taken")
        msg = Float64MultiArray()
        msg.data = array.array("d", U_NOM.tolist())
        pub_nom.publish(msg)
        _spin_until(ex, lambda: cmds and any(any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values) for d in diags),
                    "cmd and its diagnostics")

        cmd = cmds[-1]
        assert cmd.shape == (2,)
        assert np.all(np.isfinite(cmd))
        assert np.all(np.abs(cmd) <= A_MAX + 1e-12), cmd
        diag = next(d for d in diags if any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values))
        v = _values(diag)
        assert v["method"] == method
        assert v["status_code"] in ("0", "1"), v          # filtered (OK or no certified policy), not a fault
        np.testing.assert_array_equal([float(c) for c in v["cmd"].split(",")], cmd)   # the same command
    finally:
        if ex is not None:
            ex.shutdown(timeout_sec=1.0)
        for n in (helper, node):
            if n is not None:
                n.destroy_node()
