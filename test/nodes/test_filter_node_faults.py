"""The safety_filter node's fault contract over ROS, for what only the node does: the reason code of a
JointState of the wrong size, the WARN level of /diagnostics, the status timer's fallback once the
nominal is stale (``_on_timer`` -> runtime.periodic), and its last-resort guards (a runtime that raises
gives INTERNAL_ERROR, a non-finite or misshapen command is replaced), both with the fallback command
clipped to the input box.

One node (namespace ``faults``, fallback_command [2, -2] beyond the box |a| <= 0.5, status_period
0.1 s, state_timeout 60 s so no test depends on the machine's speed) and one helper, spun by one
executor. References: the core filter step on the same inputs.
"""
import array
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from sensor_msgs.msg import JointState
from std_msgs.msg import Float64MultiArray

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.ros import conversions as conv
from plcbf_ros.runtime import Decision
from ros_helpers import filter_node_io

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
X_UNCERTIFIED = np.array([-1.56, 0.3, 0.2, 0.0])    # no policy certified, the largest-H_T QP feasible
X_INSIDE = np.array([-0.5, 0.3, 1.0, -0.2])          # inside the disk: QP infeasible
U_NOM = np.array([0.5, 0.0])
CLIPPED_FALLBACK = np.array([0.5, -0.5])            # fallback_command [2, -2] in the box
FQN = "/faults/safety_filter"
WAIT_S = 20.0


@pytest.fixture(scope="module")
def node_io(ros_isolation):
    # last_state: the fallbacks are compared with the safest policy at the state as received (the default
    # 'predict' rule is tested in test/runtime/test_runtime_stale.py); nominals come at the tests' own pace
    changes = {"fallback_command": [2.0, -2.0], "state_timeout": 60.0, "nominal_timeout": 0.0, "status_period": 0.1,
               "stale_state_rule": "last_state", "control_period": 5.0}

    with filter_node_io(DI_CONFIG, "faults", changes, WAIT_S) as io:
        yield io


def _values(st):
    return {kv.key: kv.value for kv in st.values}


def _level(st):
    return st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)


def _feed(io, x=X_NEAR):
    rt = io["node"].runtime
    s0, o0 = rt.inputs["state"].stamp, rt.inputs["obstacles"].stamp
    io["state"].publish(conv.joint_state_from_state(x, NAMES, None))
    io["obstacles"].publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
    io["spin_until"](lambda: rt.inputs["state"].stamp != s0 and rt.inputs["obstacles"].stamp != o0, "inputs")


def _answer(io, n_cmd, n_diag):
    """(cmd, diagnostic) of the first answer after the given counts, or None. A command the status timer
    published for a stale nominal (status 13) is not an answer; the answer's cmd message is the one
    carrying the values its diagnostic reports."""
    for d in io["diags"][n_diag:]:
        v = _values(d)
        if v.get("cmd", "n/a") != "n/a" and v["status_code"] != str(int(Status.STALE_NOMINAL)):
            published = [c for c in io["cmds"][n_cmd:] if ",".join(repr(float(x)) for x in c) == v["cmd"]]
            return (published[0], d) if published else None
    return None


def _nominal(io, u=U_NOM):
    """Publish one nominal; return (cmd, its diagnostic status) once both arrived."""
    n_cmd, n_diag = len(io["cmds"]), len(io["diags"])
    msg = Float64MultiArray()
    msg.data = array.array("d", [float(v) for v in u])
    io["nominal"].publish(msg)
    io["spin_until"](lambda: _answer(io, n_cmd, n_diag) is not None, "cmd + diagnostics")
    return _answer(io, n_cmd, n_diag)


def _core(x, u_nom, di):
    return di.step(x, make_snapshot(OBSTACLE, 1.0, di.spec.max_obstacles), u_nom)


def test_joint_state_of_the_wrong_size_is_bad_size(node_io, di_shipped):
    _feed(node_io)
    n = len(node_io["diags"])
    node_io["state"].publish(JointState(name=NAMES, position=[-5.0, 0.2, 1.5]))
    # the status timer reports it before any command
    node_io["spin_until"](lambda: any(_values(d)["status_code"] == "21" for d in node_io["diags"][n:]), "bad size")
    cmd, diag = _nominal(node_io)
    v = _values(diag)
    assert v["status_code"] == str(int(Status.BAD_SIZE)) and v["reason"] == "bad size" and _level(diag) == 2
    assert "JointState has 4 names but 3 positions" in diag.message
    # the fallback is the safest policy at the last good state (the nominal slot holds the clipped fallback)
    _, info = _core(X_NEAR, CLIPPED_FALLBACK, di_shipped)
    np.testing.assert_allclose(cmd, np.asarray(info.u_policy)[int(np.argmax(info.H))], rtol=0, atol=1e-12)
    assert v["fallback"] == "True"
    _feed(node_io)
    assert _values(_nominal(node_io)[1])["status_code"] == "0"


@pytest.mark.parametrize("x, status", [(X_UNCERTIFIED, Status.NO_SAFE_POLICY), (X_INSIDE, Status.QP_INFEASIBLE)])
def test_defined_filter_fallbacks_are_warnings(node_io, di_shipped, x, status):
    _feed(node_io, x)
    cmd, diag = _nominal(node_io)
    u_ref, info = _core(x, U_NOM, di_shipped)
    assert int(info.status) == status
    v = _values(diag)
    assert _level(diag) == 1, (v, diag.message)                                     # WARN, not ERROR
    assert v["status_code"] == str(int(status)) and v["reason"] == status.reason
    assert v["no_safe_policy"] == str(not bool(np.any(info.safe))) and v["fallback"] == "False"
    assert v["qp_feasible"] == str(status == Status.NO_SAFE_POLICY)
    assert v["selected_policy"] == di_shipped.policy_names[int(info.selected)]
    np.testing.assert_allclose(cmd, u_ref, rtol=0, atol=1e-12)
    _feed(node_io)


def test_stale_nominal_makes_the_status_timer_publish_the_fallback(node_io, di_shipped):
    node = node_io["node"]
    _feed(node_io)
    cmd, diag = _nominal(node_io)
    assert _values(diag)["status_code"] == "0"
    n_cmd, n_diag = len(node_io["cmds"]), len(node_io["diags"])
    assert node.set_parameters([Parameter("nominal_timeout", value=0.3)])[0].successful
    try:
        # no further nominal: once it is 0.3 s old (node clock) the timer publishes a command by itself
        stale = str(int(Status.STALE_NOMINAL))
        node_io["spin_until"](lambda: len(node_io["cmds"]) > n_cmd and any(
            _values(d).get("cmd", "n/a") != "n/a" and _values(d)["status_code"] == stale for d in node_io["diags"][n_diag:]),
            "the timer's fallback command")
        timer_cmd = node_io["cmds"][n_cmd]
        diag = next(d for d in node_io["diags"][n_diag:] if _values(d).get("cmd", "n/a") != "n/a")
    finally:
        node.set_parameters([Parameter("nominal_timeout", value=0.0)])
    v = _values(diag)
    assert v["status_code"] == str(int(Status.STALE_NOMINAL)) and v["reason"] == "stale nominal" and _level(diag) == 2
    age = float(diag.message.split("nominal is ")[1].split(" s old")[0])
    assert age > 0.3 and "(nominal_timeout 0.3 s)" in diag.message
    _, info = _core(X_NEAR, CLIPPED_FALLBACK, di_shipped)
    best = int(np.argmax(info.H))
    np.testing.assert_allclose(timer_cmd, np.asarray(info.u_policy)[best], rtol=0, atol=1e-12)
    assert v["selected_policy"] == di_shipped.policy_names[best] == "stop"
    assert v["fallback"] == "True" and v["qp_feasible"] == "n/a"
    assert v["intervening"] == "True" and v["intervention_norm"] == "n/a"      # no nominal to compare with
    assert v["nominal"] == "n/a"


def test_a_runtime_that_raises_gives_internal_error_and_the_clipped_fallback_command(node_io, monkeypatch):
    _feed(node_io)

    def boom(u_nom, t):
        raise RuntimeError("boom")

    monkeypatch.setattr(node_io["node"].runtime, "on_nominal", boom)
    cmd, diag = _nominal(node_io)
    monkeypatch.undo()
    np.testing.assert_array_equal(cmd, CLIPPED_FALLBACK)
    v = _values(diag)
    assert v["status_code"] == str(int(Status.INTERNAL_ERROR)) and v["reason"] == "internal error"
    assert _level(diag) == 2 and "runtime raised RuntimeError('boom')" in diag.message
    assert v["fallback"] == "True" and v["selected_policy"] == "fallback_command" and v["cmd"] == "0.5,-0.5"
    assert _values(_nominal(node_io)[1])["status_code"] == "0"            # the node carries on


@pytest.mark.parametrize("bad_u", [[np.nan, 0.1], [0.2, -np.inf], [0.1, 0.2, 0.3]])
def test_publish_replaces_a_non_finite_or_misshapen_command(node_io, monkeypatch, bad_u):
    _feed(node_io)
    forged = Decision(np.array(bad_u), Status.OK, "forged by the test", u_nom=U_NOM.copy())
    monkeypatch.setattr(node_io["node"].runtime, "on_nominal", lambda u_nom, t: forged)
    cmd, diag = _nominal(node_io)
    monkeypatch.undo()
    np.testing.assert_array_equal(cmd, CLIPPED_FALLBACK)
    assert _values(diag)["cmd"] == "0.5,-0.5"                 # the diagnostics report what was published
    v = _values(diag)                                          # ... and say that the guard replaced it
    assert v["status_code"] == str(int(Status.INTERNAL_ERROR)) and v["fallback"] == "True", v
    assert "last-resort guard" in diag.message and v["selected_policy"] == "fallback_command"
