"""The safety_filter node's run-time controls: live parameters (validated, no recompilation), the
``mode`` parameter (shadow / pass_through), the ~/enable service and the state age in /diagnostics.

References: a filter freshly built with the new value (for live parameters), the nominal itself
(pass-through and shadow), and the core step on the same inputs (shadow_cmd).
"""
import array
from pathlib import Path

import numpy as np
import pytest

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402
from std_srvs.srv import SetBool  # noqa: E402

from plcbf_ros.config import load_filter  # noqa: E402
from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from ros_helpers import spun_nodes  # noqa: E402

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
U_NOM = np.array([0.5, 0.0])
WAIT_S = 10.0
STATE_TIMEOUT = 60.0       # no test here may depend on how fast the machine answers


@pytest.fixture(scope="module")
def live(ros_isolation):
    def make():
        params = [p for p in overrides_from_file(DI_CONFIG, "safety_filter")
                  if p.name not in ("nominal_timeout", "state_timeout")]
        yield SafetyFilterNode(parameter_overrides=params + [Parameter("nominal_timeout", value=0.0),
                                                             Parameter("state_timeout", value=STATE_TIMEOUT)],
                               namespace="live")
        yield rclpy.create_node("live_test_helper", namespace="live")

    with spun_nodes(make, WAIT_S) as ((node, helper), spin_until):
        h = {"node": node, "cmds": [], "shadow": [], "diags": [], "spin_until": spin_until,
             "state": helper.create_publisher(JointState, "state", 10),
             "obs": helper.create_publisher(PointCloud2, "obstacles", 10),
             "nominal": helper.create_publisher(Float64MultiArray, "nominal_cmd", 10),
             "enable": helper.create_client(SetBool, "/live/safety_filter/enable")}
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: h["cmds"].append(np.array(m.data)), 50)
        helper.create_subscription(Float64MultiArray, "/live/safety_filter/shadow_cmd",
                                   lambda m: h["shadow"].append(np.array(m.data)), 50)
        helper.create_subscription(DiagnosticArray, "/diagnostics",
                                   lambda m: h["diags"].extend(s for s in m.status if "/live/" in s.hardware_id
                                                               or "live" in s.name), 50)
        spin_until(lambda: h["state"].get_subscription_count() and h["obs"].get_subscription_count()
                   and h["nominal"].get_subscription_count() and node.pub_cmd.get_subscription_count()
                   and node.pub_shadow.get_subscription_count() and h["enable"].service_is_ready(), "discovery")
        yield h


def _command(h, x=X_NEAR, stamp=None):
    """Feed state (optionally header-stamped) and obstacles, send U_NOM; return (cmd, diagnostic values)."""
    rt = h["node"].runtime
    s0 = rt.inputs["state"].stamp
    h["state"].publish(conv.joint_state_from_state(x, ["px", "py", "vx", "vy"], stamp))
    h["spin_until"](lambda: rt.inputs["state"].stamp != s0, "state")
    o0 = rt.inputs["obstacles"].stamp
    h["obs"].publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
    h["spin_until"](lambda: rt.inputs["obstacles"].stamp != o0, "obstacles")
    n_cmd, n_diag = len(h["cmds"]), len(h["diags"])
    msg = Float64MultiArray()
    msg.data = array.array("d", U_NOM)
    h["nominal"].publish(msg)
    h["spin_until"](lambda: len(h["cmds"]) > n_cmd and any(any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values)
                                                           for d in h["diags"][n_diag:]), "cmd")
    diag = next(d for d in h["diags"][n_diag:] if any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values))
    return h["cmds"][-1], {kv.key: kv.value for kv in diag.values}, diag


def _reference(x=X_NEAR, **overrides):
    filt = load_filter(DI_CONFIG, overrides=overrides or None)
    return filt.step(x, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles), U_NOM)[0]


def test_live_alpha_applies_without_recompiling(live):
    node = live["node"]
    before = _command(live)[0]
    np.testing.assert_allclose(before, _reference(), atol=1e-9)
    compiled = node.filter._pure._cache_size()
    res = node.set_parameters([Parameter("alpha", value=0.4), Parameter("robot_radius", value=0.6)])
    assert all(r.successful for r in res)
    after = _command(live)[0]
    np.testing.assert_allclose(after, _reference(alpha=0.4, robot_radius=0.6), atol=1e-9)
    assert np.linalg.norm(after - before) > 1e-6
    assert node.filter._pure._cache_size() == compiled          # same shapes: the same compiled step
    node.set_parameters([Parameter("alpha", value=1.0), Parameter("robot_radius", value=0.55)])


def test_invalid_or_structural_changes_are_rejected_with_the_reason(live):
    node = live["node"]
    (res,) = node.set_parameters([Parameter("alpha", value=-2.0)])
    assert not res.successful and "alpha" in res.reason
    assert node.get_parameter("alpha").value == 1.0
    (res,) = node.set_parameters([Parameter("alpha", value=50.0)])     # alpha dt > 1 with the sampled condition
    assert not res.successful and "alpha" in res.reason
    (res,) = node.set_parameters([Parameter("horizon", value=3.0)])     # structural: read-only descriptor
    assert not res.successful and "read-only parameter: horizon" in res.reason
    (res,) = node.set_parameters([Parameter("state_timeout", value=-1.0)])
    assert not res.successful and "state_timeout" in res.reason
    assert node.runtime.timeouts["state"] == STATE_TIMEOUT
    (res,) = node.set_parameters([Parameter("state_timeout", value=STATE_TIMEOUT + 0.8)])
    assert res.successful and node.runtime.timeouts["state"] == STATE_TIMEOUT + 0.8
    node.set_parameters([Parameter("state_timeout", value=STATE_TIMEOUT)])
    np.testing.assert_allclose(_command(live)[0], _reference(), atol=1e-9)


def test_shadow_mode_publishes_the_nominal_and_the_shadow_command(live):
    node = live["node"]
    assert node.set_parameters([Parameter("mode", value="shadow")])[0].successful
    n = len(live["shadow"])
    cmd, values, diag = _command(live)
    np.testing.assert_array_equal(cmd, U_NOM)
    live["spin_until"](lambda: len(live["shadow"]) > n, "shadow_cmd")
    np.testing.assert_allclose(live["shadow"][-1], _reference(), atol=1e-9)
    assert values["mode"] == "shadow" and values["shadow_intervening"] == "True"
    assert (diag.level[0] if isinstance(diag.level, bytes) else int(diag.level)) >= 1      # WARN while not filtering
    assert not node.set_parameters([Parameter("mode", value="off")])[0].successful
    assert node.set_parameters([Parameter("mode", value="filter")])[0].successful
    np.testing.assert_allclose(_command(live)[0], _reference(), atol=1e-9)


def test_enable_service_switches_to_pass_through_and_back(live):
    def call(flag):
        fut = live["enable"].call_async(SetBool.Request(data=flag))
        live["spin_until"](fut.done, "enable")
        return fut.result()

    assert "pass_through" in call(False).message
    cmd, values, _ = _command(live)
    np.testing.assert_array_equal(cmd, U_NOM)
    assert values["mode"] == "pass_through"
    assert call(True).success
    np.testing.assert_allclose(_command(live)[0], _reference(), atol=1e-9)


def test_state_age_is_reported(live):
    clock = live["node"].get_clock()
    now = clock.now().nanoseconds
    _, values, _ = _command(live, stamp=now - 150_000_000)           # a state stamped 0.15 s ago
    answered = clock.now().nanoseconds
    # the node clock at the decision lies between the stamp's base and the answer's arrival here
    assert 0.15 <= float(values["state_age_s"]) <= (answered - now) * 1e-9 + 0.15
    assert values["state_predicted"] == "False"                       # predict_state_to_now is off here
