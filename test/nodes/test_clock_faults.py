"""Clock faults (issue 15.4): node time jumping backwards (a bag loop) or forwards (sim time skipping).

The runtime (plcbf_ros/runtime.py) sees every input with its node time. A jump drops the state and the
timed inputs (their stamps are on the old time line), keeps untimed ones (a static map), publishes the
fallback with status CLOCK_JUMP until the dropped inputs arrive again, and recovers without a restart.
The first tests are ROS-free with explicit times; the last drives a node on sim time over ROS.
"""
import time
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import FilterRuntime

OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_FAR = np.array([-8.0, 3.0, 0.5, 0.0])      # far from the obstacle: the nominal passes unchanged
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])     # heading at it: the filter intervenes
U_NOM = np.array([0.5, 0.0])
TIMED = {"state": 0.5, "obstacles": 0.5, "friction": 0.0, "nominal": 0.5}


def _fed(filt, t, timeouts=TIMED, x=X_FAR, **kw):
    rt = FilterRuntime(filt, dict(timeouts), **kw)
    rt.on_state(x, t)
    rt.on_obstacles(OBSTACLE, t)
    assert rt.on_nominal(U_NOM, t).status == Status.OK
    return rt


def test_backward_jump_drops_the_timed_inputs_until_they_arrive_again(di_shipped):
    rt = _fed(di_shipped, 100.0)
    # Time goes back 40 s (a bag replayed in a loop). Without the jump check the old state would look
    # fresh (t - stamp < 0 < timeout) and be filtered as the robot's present state.
    d = rt.on_nominal(U_NOM, 60.0)
    assert d.status == Status.CLOCK_JUMP and d.fallback
    assert "back 40.000 s" in d.detail and "waiting for state, obstacles" in d.detail
    assert rt.clock_jumps == 1 and "100.000 -> 60.000" in rt.last_clock_jump
    assert np.all(np.isfinite(d.u))
    rt.on_state(X_FAR, 60.01)
    d = rt.on_nominal(U_NOM, 60.02)
    assert d.status == Status.CLOCK_JUMP and "waiting for obstacles" in d.detail
    rt.on_obstacles(OBSTACLE, 60.03)
    d = rt.on_nominal(U_NOM, 60.04)
    assert d.status == Status.OK and np.allclose(d.u, U_NOM)
    assert rt.clock_jumps == 1          # recovered: no further jump, no restart


def test_recovered_command_uses_the_new_state_not_the_old_one(di_shipped):
    rt = _fed(di_shipped, 100.0, x=X_FAR)
    rt.on_state(X_NEAR, 60.0)            # first message after the jump: the new state line
    rt.on_obstacles(OBSTACLE, 60.0)
    d = rt.on_nominal(U_NOM, 60.01)
    u_ref, _ = di_shipped.step(X_NEAR, make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles), U_NOM)
    assert d.status == Status.OK and np.allclose(d.u, np.asarray(u_ref), atol=1e-12)
    assert not np.allclose(d.u, U_NOM)   # the filter intervened: X_NEAR was used, X_FAR was dropped


def test_forward_jump_beyond_the_threshold(di_shipped):
    rt = _fed(di_shipped, 10.0, clock_jump_threshold=1.0)
    rt.on_state(X_FAR, 10.9)             # 0.9 s gap: not a jump
    assert rt.clock_jumps == 0
    d = rt.on_nominal(U_NOM, 16.0)       # 5.1 s ahead
    assert d.status == Status.CLOCK_JUMP and "ahead 5.100 s" in d.detail
    assert rt.clock_jumps == 1


def test_forward_detection_off_leaves_the_timeouts_in_charge(di_shipped):
    rt = _fed(di_shipped, 10.0, clock_jump_threshold=0.0)
    d = rt.on_nominal(U_NOM, 16.0)
    assert rt.clock_jumps == 0 and d.status == Status.STALE_STATE


def test_untimed_static_map_survives_a_jump(di_shipped):
    """obstacles_timeout 0 (a map published once, transient-local): kept across the jump and still used."""
    rt = _fed(di_shipped, 100.0, timeouts={**TIMED, "obstacles": 0.0}, x=X_NEAR)
    rt.on_state(X_NEAR, 50.0)
    d = rt.on_nominal(U_NOM, 50.01)
    assert d.status == Status.OK, d.detail
    assert not np.allclose(d.u, U_NOM)   # the kept obstacle still makes the filter intervene
    assert rt.clock_jumps == 1


def test_nominal_timeout_counts_from_the_jump(di_shipped):
    """After a backward jump the stale-nominal fallback still fires nominal_timeout after the jump."""
    rt = _fed(di_shipped, 100.0)
    rt.on_state(X_FAR, 60.0)
    rt.on_obstacles(OBSTACLE, 60.0)
    d, status, _ = rt.periodic(60.2)
    assert d is None and status == Status.OK
    d, status, detail = rt.periodic(60.6)
    assert status == Status.STALE_NOMINAL and d is not None and d.fallback


def test_invalid_threshold_is_rejected(di_shipped):
    with pytest.raises(ValueError, match="clock_jump_threshold"):
        FilterRuntime(di_shipped, dict(TIMED), clock_jump_threshold=-1.0)


# ------------------------------------------------------------------------------------------- over ROS
DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NS = "clock_fault_test"


def test_node_on_sim_time_recovers_from_a_backward_jump(ros_isolation):
    import rclpy
    from diagnostic_msgs.msg import DiagnosticArray
    from rclpy.parameter import Parameter
    from rosgraph_msgs.msg import Clock
    from sensor_msgs.msg import JointState, PointCloud2
    from std_msgs.msg import Float64MultiArray

    from plcbf_ros.nodes.common import overrides_from_file
    from plcbf_ros.nodes.safety_filter import SafetyFilterNode
    from plcbf_ros.ros import conversions as conv

    from ros_helpers import spun_nodes

    cmds, diags = [], []

    def make():
        params = [p for p in overrides_from_file(DI_CONFIG, "safety_filter")
                  if p.name not in ("state_timeout", "nominal_timeout", "obstacles_timeout")]
        params += [Parameter("use_sim_time", value=True), Parameter("state_timeout", value=0.5),
                   Parameter("obstacles_timeout", value=0.5), Parameter("nominal_timeout", value=0.0)]
        node = SafetyFilterNode(parameter_overrides=params, namespace=NS)
        yield node
        helper = rclpy.create_node("clock_fault_helper", namespace=NS)
        helper.create_subscription(Float64MultiArray, "cmd", lambda m: cmds.append(np.array(m.data)), 50)
        helper.create_subscription(DiagnosticArray, "/diagnostics", lambda m: diags.extend(
            {kv.key: kv.value for kv in s.values} for s in m.status if NS in s.hardware_id), 50)
        yield helper

    with spun_nodes(make, wait_s=20.0) as ((node, helper), spin_until):
        pubs = {"clock": helper.create_publisher(Clock, "/clock", 10),
                "state": helper.create_publisher(JointState, "state", 10),
                "obstacles": helper.create_publisher(PointCloud2, "obstacles", 10),
                "nominal": helper.create_publisher(Float64MultiArray, "nominal_cmd", 10)}
        spin_until(lambda: all(p.get_subscription_count() >= 1 for p in pubs.values())
                   and node.pub_cmd.get_subscription_count() >= 1, "discovery")

        def at(t, inputs=True):
            """Set sim time to t (and wait until the node has it), then optionally send the inputs."""
            pubs["clock"].publish(Clock(clock=conv.to_time_msg(int(round(t * 1e9)))))
            spin_until(lambda: abs(node.get_clock().now().nanoseconds * 1e-9 - t) < 1e-6, f"sim time {t}")
            if inputs:
                pubs["state"].publish(conv.joint_state_from_state(X_FAR, node.state_names, None))
                pubs["obstacles"].publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
                n = node.runtime.inputs
                spin_until(lambda: n["state"].stamp == t and n["obstacles"].stamp == t, "inputs")

        def answer():
            before = len(cmds), sum(d.get("cmd", "n/a") != "n/a" for d in diags)
            pubs["nominal"].publish(conv.command_to_msg(U_NOM))
            spin_until(lambda: len(cmds) > before[0] and sum(d.get("cmd", "n/a") != "n/a" for d in diags) > before[1], "answer")
            return cmds[-1], [d for d in diags if d.get("cmd", "n/a") != "n/a"][-1]

        at(100.0)
        u, d = answer()
        assert d["reason"] == "ok" and np.allclose(u, U_NOM) and d["clock_jumps"] == "0"
        at(40.0, inputs=False)                       # the bag loops: time goes back 60 s
        u, d = answer()
        assert d["reason"] == "clock jump" and d["clock_jumps"] == "1", d
        assert "back 60.000 s" in d["last_clock_jump"] and np.all(np.isfinite(u))
        at(40.5)                                     # fresh inputs on the new time line
        u, d = answer()
        assert d["reason"] == "ok" and np.allclose(u, U_NOM) and d["clock_jumps"] == "1"
