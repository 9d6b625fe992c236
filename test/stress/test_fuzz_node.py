"""test/stress/fuzz_node.py: its message stream, its command checks, and fuzzes of a live node over ROS.

The stream's labels are checked against the library's own input checks (conversions + Plausibility), so
'invalid' means "the node must reject it"; the live runs start the real safety_filter process. The
default suite runs 300 messages against the double integrator; ``pytest -m stress`` runs 100000 messages
against each scenario's node (about 10 min each on a 2-core VM).
"""
import importlib.util
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]


def _load(name, path):
    spec = importlib.util.spec_from_file_location(name, path)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module


fuzz = _load("fuzz_node_stress", REPO / "test" / "stress" / "fuzz_node.py")
# A domain of its own: not the in-process, launch or quadrotor-launch domains of test/conftest.py.
_ros_ids = _load("ros_conftest_ids", REPO / "test" / "conftest.py")
FUZZ_DOMAIN_ID = _ros_ids.FUZZ_DOMAIN_ID
FIXED_CLOCK_NS = 1_700_000_000_123_456_789


@pytest.fixture(scope="module")
def di_target():
    return fuzz.Target("double_integrator")


def _first(fuzzer, count):
    out = []
    for burst in fuzzer.bursts():
        out += burst
        if len(out) >= count:
            return out[:count]


def test_message_stream_is_a_function_of_the_seed(di_target):
    def stream(seed):     # repr: every field (CDR bytes are not comparable: their padding is uninitialised)
        msgs = _first(fuzz.MessageFuzzer(di_target, seed, now_ns=lambda: FIXED_CLOCK_NS), 400)
        return [(kind, topic, repr(m)) for kind, topic, m in msgs]

    a = stream(7)
    assert a == stream(7)
    assert a != stream(8)
    assert len({kind for kind, _, _ in a}) > 20


def _rejected(topic, msg, target):
    """Whether the library's input checks refuse ``msg`` (independent of the fuzzer's labels)."""
    from plcbf_ros.ros import conversions as conv
    from plcbf_ros.runtime import Plausibility

    plaus = Plausibility()
    try:
        if topic == "state":
            x = conv.state_from_joint_state(msg, target.state_names)
            return plaus.state_problem(x, target.state_names, target.position_indices,
                                       target.velocity_indices) is not None
        if topic == "obstacles":
            return plaus.obstacle_problem(conv.obstacles_from_cloud(msg)) is not None
        if topic == "friction":
            mu = float(msg.data)
            return not (np.isfinite(mu) and mu > 0) or plaus.friction_problem(mu) is not None
        if topic == "plan":
            conv.plan_from_msg(msg, target.m)
        elif topic == "path":
            conv.path_from_msg(msg, len(target.position_indices))
        else:
            conv.command_from_msg(msg, target.m)
        return False
    except conv.MessageError:
        return True


def test_every_kind_is_sent_and_rejected_exactly_when_labelled_invalid(di_target):
    msgs = _first(fuzz.MessageFuzzer(di_target, 0, now_ns=lambda: FIXED_CLOCK_NS), 10_000)
    kinds = {kind for kind, _, _ in msgs}
    catalogue = {f"{t}.{k}" for table in (fuzz.EDGE_KINDS, fuzz.INVALID_KINDS) for t, ks in table.items() for k in ks}
    assert catalogue | {f"{t}.valid" for t in fuzz.TOPICS} | {"nominal.flood"} == kinds
    wrong = sorted({kind for kind, topic, msg in msgs if _rejected(topic, msg, di_target) != fuzz.is_invalid(kind)})
    assert wrong == []


def test_checker_flags_nan_wrong_length_out_of_box_and_bad_diagnostics():
    from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue
    from std_msgs.msg import Float64MultiArray, MultiArrayDimension

    from plcbf_ros.ros.conversions import command_to_msg

    checker = fuzz.CommandChecker([-0.5, -0.5], [0.5, 0.5])
    checker.on_cmd(command_to_msg([0.5, -0.25]))
    assert checker.bad == 0 and checker.commands == 1

    def raw(values, size=2):
        msg = Float64MultiArray(data=values)
        msg.layout.dim = [MultiArrayDimension(label="inputs", size=size, stride=size)]
        return msg

    for bad in (raw([float("nan"), 0.0]), raw([0.0, float("-inf")]), raw([0.1, 0.2, 0.3], 3), raw([0.6, 0.0]),
                raw([0.0, -0.51]), Float64MultiArray(data=[0.0, 0.0])):
        checker.on_cmd(bad)
    assert checker.bad == 6 and checker.commands == 7

    def diag(cmd):
        values = [KeyValue(key="status_code", value="0"), KeyValue(key="reason", value="ok")]
        values += [] if cmd is None else [KeyValue(key="cmd", value=cmd)]
        return DiagnosticArray(status=[DiagnosticStatus(name="safety_filter: PL-CBF safety filter", values=values)])

    checker.on_diagnostics(diag("0.1,-0.2"))
    checker.on_diagnostics(diag(None))
    assert checker.bad == 6 and checker.diag_commands == 1
    checker.on_diagnostics(diag("nan,0.0"))
    assert checker.bad == 7 and checker.status_counts["0 ok"] == 2 and checker.timer_status_counts["0 ok"] == 1
    report = {"bad_commands": checker.bad, "commands_checked": checker.commands, "recovered": True}
    assert fuzz.failures(report) == ["7 bad commands"]
    assert fuzz.failures(dict(report, bad_commands=0)) == []


def test_live_node_survives_300_fuzzed_messages(tmp_path):
    r = fuzz.run_fuzz("double_integrator", 300, seed=6, out=tmp_path, domain_id=FUZZ_DOMAIN_ID, quiet=True,
                      startup_s=120.0)
    _check_run(r, 300)


def _check_run(r, messages):
    print(fuzz.format_report(r))
    assert r["messages_sent"] == messages
    assert r["failures"] == [], r["failures"]
    assert r["bad_commands"] == 0 and r["node_exits"] == 0 and r["node_alive_at_end"]
    assert r["commands_checked"] > 10 and r["diagnostic_commands_checked"] > 10
    assert r["invalid_sent"] > 30
    non_ok = {int(label.split()[0]) for label in r["status_counts"]} - {0}
    input_faults = {3, 4, 5, 20, 21, 22, 23, 24}       # non-finite / bad names / size / cloud / implausible
    assert len(non_ok & input_faults) >= 3, r["status_counts"]
    assert r["recovered"]


@pytest.mark.stress
@pytest.mark.parametrize("scenario", ["double_integrator", "highway", "quadrotor"])
def test_live_node_survives_100000_fuzzed_messages(tmp_path, scenario):
    r = fuzz.run_fuzz(scenario, 100_000, seed=0, out=tmp_path, domain_id=FUZZ_DOMAIN_ID, quiet=True,
                      startup_s=300.0)
    _check_run(r, 100_000)
