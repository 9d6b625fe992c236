"""The safety_filter node's /diagnostics as a monitor sees it: an idle node is waiting (WARN), not faulty,
and every message carries one key set, in one order, whatever published it (a status-timer tick before
the first nominal, an answer, the timer's fallback for a stale nominal, an answer in shadow mode).

One node (namespace ``diagkeys``, status_period 0.1 s, nominal_timeout 0.3 s) and one helper, spun by one
executor. The idle node's messages are collected in the fixture, before any nominal is sent.
"""
import array
from pathlib import Path

import numpy as np
import pytest
from rclpy.parameter import Parameter
from std_msgs.msg import Float64MultiArray

from plcbf_ros.core.status import Status
from plcbf_ros.ros import conversions as conv
from ros_helpers import filter_node_io

DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
FQN = "/diagkeys/safety_filter"
WAIT_S = 20.0


def _values(st):
    return {kv.key: kv.value for kv in st.values}


def _level(st):
    return st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)


def _keys(st):
    return [kv.key for kv in st.values]


@pytest.fixture(scope="module")
def node_io(ros_isolation):
    changes = {"state_timeout": 60.0, "nominal_timeout": 0.3, "status_period": 0.1, "control_period": 5.0}
    with filter_node_io(DI_CONFIG, "diagkeys", changes, WAIT_S) as io:
        spin_until = io["spin_until"]
        # idle: no input, no nominal yet; then the state and obstacles, still no nominal
        spin_until(lambda: len(io["diags"]) >= 2, "status ticks of the idle node")
        io["idle_no_inputs"] = io["diags"][-1]
        _feed(io)
        n = len(io["diags"])
        spin_until(lambda: len(io["diags"]) > n + 1, "status ticks with inputs, no nominal")
        io["idle"] = io["diags"][-1]
        assert not io["cmds"], "an idle node publishes no cmd"
        yield io


def _feed(io):
    rt = io["node"].runtime
    s0, o0 = rt.inputs["state"].stamp, rt.inputs["obstacles"].stamp
    io["state"].publish(conv.joint_state_from_state(X_NEAR, NAMES, None))
    io["obstacles"].publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
    io["spin_until"](lambda: rt.inputs["state"].stamp != s0 and rt.inputs["obstacles"].stamp != o0, "inputs")


def _answer(io, u=(0.5, 0.0)):
    """Publish one nominal; the diagnostic of its answer (the one whose 'nominal' is this command)."""
    n = len(io["diags"])
    msg = Float64MultiArray()
    msg.data = array.array("d", [float(v) for v in u])
    io["nominal"].publish(msg)
    want = ",".join(repr(float(v)) for v in u)
    io["spin_until"](lambda: any(_values(d).get("nominal") == want for d in io["diags"][n:]), "the answer")
    return next(d for d in io["diags"][n:] if _values(d).get("nominal") == want)


def test_an_idle_node_is_waiting_not_in_error(node_io):
    for st in (node_io["idle_no_inputs"], node_io["idle"]):
        v = _values(st)
        assert _level(st) == 1, (v, st.message)                             # WARN, not ERROR
        assert v["status_code"] == str(int(Status.WAITING_FOR_NOMINAL)) and v["reason"] == "waiting for nominal"
        assert st.message.startswith("waiting for the first nominal command on /diagkeys/nominal_cmd"), st.message
        assert v["cmd"] == "n/a" and v["nominal"] == "n/a"
    # before any input the detail also says what else is missing (it is not the status: no command is due)
    assert "(meanwhile: no state received yet)" in node_io["idle_no_inputs"].message
    assert "meanwhile" not in node_io["idle"].message


def test_timer_ticks_and_answers_carry_one_key_set(node_io, di_shipped):
    idle = node_io["idle"]
    _feed(node_io)
    answer = _answer(node_io)
    assert _values(answer)["status_code"] == "0" and _values(answer)["cmd"] != "n/a"
    # the timer's fallback once the nominal is 0.3 s old (a command, but no answer)
    n = len(node_io["diags"])
    stale = str(int(Status.STALE_NOMINAL))
    node_io["spin_until"](lambda: any(_values(d)["status_code"] == stale for d in node_io["diags"][n:]), "stale nominal")
    timer_cmd = next(d for d in node_io["diags"][n:] if _values(d)["status_code"] == stale)
    assert _values(timer_cmd)["cmd"] != "n/a" and _values(timer_cmd)["nominal_dropped_now"] == "n/a"
    node = node_io["node"]
    assert node.set_parameters([Parameter("mode", value="shadow")])[0].successful
    try:
        _feed(node_io)
        shadow = _answer(node_io)
    finally:
        assert node.set_parameters([Parameter("mode", value="filter")])[0].successful
    assert _values(shadow)["shadow_cmd"] != "n/a"
    keys = _keys(answer)
    assert len(set(keys)) == len(keys)
    for name in di_shipped.policy_names:
        assert f"H.{name}" in keys and f"volume.{name}" in keys
    for other in (idle, timer_cmd, shadow):
        assert _keys(other) == keys, sorted(set(keys) ^ set(_keys(other)))
