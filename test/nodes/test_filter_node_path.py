"""The safety_filter node with the quadrotor config in-process: nominal_path (nav_msgs/Path) reaches
the waypoint policy, and obstacles beyond max_obstacles are reported as dropped.

A small library (library_count 2: two headings + the waypoint nominal) keeps the JIT warm-up short.
"""
import time
from pathlib import Path

import numpy as np
import pytest

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from nav_msgs.msg import Path as PathMsg  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.scenarios.quadrotor import STATE_NAMES, WAYPOINTS, static_obstacles  # noqa: E402

QUAD_CONFIG = Path(__file__).resolve().parents[2] / "config" / "quadrotor.yaml"
NS = "quad_path_test"
CHANGES = {"library_file": "quadrotor_library.yaml", "library_count": 2, "max_obstacles": 20, "state_timeout": 0.0, "obstacles_timeout": 0.0,
           "nominal_timeout": 0.0}
PATH = np.asarray(WAYPOINTS[:2])              # start -> first target (30, 10)
X0 = np.zeros(12)
X0[0:2] = (12.0, 10.0)
X0[3] = 2.0                                   # flying along +x, toward the first target
OBSTACLES = np.concatenate([static_obstacles(),
                            [[40.0 + 3 * k, 5.0, 0.0, 0.0, 0.0, 0.0, 1.0] for k in range(6)]])   # 16 + 6 = 22
WAIT_S = 15.0


def _overrides():
    base = [p for p in overrides_from_file(QUAD_CONFIG, "safety_filter") if p.name not in CHANGES]
    return base + [Parameter(k, value=v) for k, v in CHANGES.items()]


@pytest.fixture(scope="module")
def quad(ros_isolation):
    rclpy.init()
    node = helper = ex = None
    try:
        node = SafetyFilterNode(parameter_overrides=_overrides(), namespace=NS)
        helper = rclpy.create_node("quad_path_test_helper", namespace=NS)
        ex = SingleThreadedExecutor()
        ex.add_node(node)
        ex.add_node(helper)
        h = {"node": node, "helper": helper, "ex": ex, "diags": [],
             "state": helper.create_publisher(JointState, "state", 10),
             "obstacles": helper.create_publisher(PointCloud2, "obstacles", 10),
             "path": helper.create_publisher(PathMsg, "nominal_path", 10),
             "nominal": helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)}
        helper.create_subscription(DiagnosticArray, "/diagnostics",
                                   lambda m: h["diags"].extend(s for s in m.status if "PL-CBF" in s.name), 50)

        def spin_until(cond, what):
            deadline = time.monotonic() + WAIT_S
            while not cond():
                assert time.monotonic() < deadline, f"timed out waiting for {what}"
                ex.spin_once(timeout_sec=0.02)

        h["spin_until"] = spin_until
        spin_until(lambda: all(h[k].get_subscription_count() >= 1 for k in ("state", "obstacles", "path", "nominal"))
                   and node.pub_diag.get_subscription_count() >= 1, "discovery")
        yield h
    finally:
        if ex is not None:
            ex.shutdown(timeout_sec=1.0)
        for n in (helper, node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()


def _send(h, key, msg):
    inp = h["node"].runtime.inputs[key]
    stamp0 = inp.stamp
    h[key].publish(msg)
    h["spin_until"](lambda: inp.stamp != stamp0, key)


def _nominal(h, u):
    n = len(h["diags"])
    h["nominal"].publish(conv.command_to_msg(u))
    h["spin_until"](lambda: any(any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values) for d in h["diags"][n:]), "diagnostics")
    d = next(d for d in h["diags"][n:] if any(kv.key == "cmd" and kv.value != "n/a" for kv in d.values))
    return {kv.key: kv.value for kv in d.values}


def test_path_reaches_the_waypoint_policy_and_dropped_obstacles_are_reported(quad):
    node = quad["node"]
    filt = node.filter
    assert "nominal" in filt.policy_names
    _send(quad, "state", conv.joint_state_from_state(X0, STATE_NAMES, None))
    _send(quad, "obstacles", conv.obstacles_to_cloud(OBSTACLES, "map", None))
    u_nom = np.zeros(4)

    # before any path: the waypoint policy has nothing to follow
    no_path = _nominal(quad, u_nom)
    assert no_path["path_points"] == "0"
    assert no_path["obstacles_dropped"] == str(len(OBSTACLES) - 20)

    _send(quad, "path", conv.path_to_msg(PATH, "map", None))
    np.testing.assert_array_equal(node.runtime.inputs["path"].value, PATH)
    with_path = _nominal(quad, u_nom)
    assert with_path["path_points"] == "2"
    assert with_path["obstacles_dropped"] == str(len(OBSTACLES) - 20)

    # the node's H of the waypoint policy is the core's with the path, and differs without it
    snap = make_snapshot(OBSTACLES, 1.0, filt.spec.max_obstacles, reference_position=X0[:2])
    _, info_path = filt.step(X0, snap, u_nom, None, PATH)
    _, info_none = filt.step(X0, snap, u_nom, None, None)
    i = list(filt.policy_names).index("nominal")
    assert float(with_path["H.nominal"]) == pytest.approx(float(info_path.H[i]), abs=1e-9)
    assert float(no_path["H.nominal"]) == pytest.approx(float(info_none.H[i]), abs=1e-9)
    assert abs(float(info_path.H[i]) - float(info_none.H[i])) > 1e-3


def test_bad_path_is_ignored_and_the_last_good_one_kept(quad):
    node = quad["node"]
    _send(quad, "path", conv.path_to_msg(PATH, "map", None))
    stamp = node.runtime.inputs["path"].stamp
    bad = conv.path_to_msg(PATH, "map", None)
    bad.poses[1].header.frame_id = "base_link"
    quad["path"].publish(bad)
    # the good message that follows proves the bad one was taken (and ignored) first
    _send(quad, "path", conv.path_to_msg(PATH[:1], "map", None))
    assert node.runtime.inputs["path"].stamp != stamp
    np.testing.assert_array_equal(node.runtime.inputs["path"].value, PATH[:1])
    assert _nominal(quad, np.zeros(4))["path_points"] == "1"
