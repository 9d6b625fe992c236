"""plcbf-record stores the running safety_filter node's parameters in the bag, and plcbf-replay uses them.

A real SafetyFilterNode (this process, root namespace of the test's private domain, alpha 0.7 instead of the
shipped 1.0) answers nominals while plcbf-record (a separate process) records; the recorder reads the node's
parameters through its parameter services. References: the node's own declared parameters (read in this
process, not over the services) with the shipped library file loaded as YAML; the commands the node sent,
which the offline replay must reproduce from the bag alone. A copy of the bag with alpha put back to 1.0, and
an explicit --params with the shipped file, must not reproduce them: the stored value is the one that matters.
A live change of alpha after the last answer is a warning and is named in the record, the stored values unchanged.
No assertion depends on speed: waits have deadlines that only bound a hang.
"""
import json
import signal
import subprocess
import sys
from pathlib import Path

import numpy as np
import pytest
import yaml

import rclpy  # noqa: E402  (a missing rclpy fails the session: test/required_packages.py)

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.nodes.common import overrides_from_file, parameters_as_dict  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.replay import cli as replay_cli  # noqa: E402
from plcbf_ros.replay.offline import compare  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.ros.bag import BagError, copy_bag, read_bag, read_metadata  # noqa: E402
from plcbf_ros.ros.node_params import RUN_METADATA  # noqa: E402
from ros_helpers import spun_nodes  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"
DI_LIBRARY = REPO / "config" / "double_integrator_library.yaml"
HANG_S = 30.0
ALPHA = 0.7                     # not the shipped 1.0: the replay must take it from the bag
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
# heading for the obstacle at 1.5 m/s with a nominal that accelerates: the filter intervenes, alpha matters
STATES = [np.array([-5.0 + 0.15 * k, 0.2 + 0.02 * k, 1.5, 0.0]) for k in range(8)]
U_NOM = np.array([0.5, 0.0])


def _recorder(bag, *args):
    return subprocess.Popen([sys.executable, "-m", "plcbf_ros.ros.record_cli", "-o", str(bag), "--flush", "0.2",
                             *args], cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _answers_on_disk(bag):
    """The node's answers (diagnostics with a cmd) the unfinished file holds."""
    try:
        return sum(1 for _, _, _, m in read_bag(bag, topics=["/diagnostics"], recover=True) for s in m.status
                   if any(kv.key == "cmd" and kv.value != "n/a" for kv in s.values))
    except BagError:
        return 0


@pytest.fixture
def filter_node(ros_isolation):
    def make():
        params = [p for p in overrides_from_file(DI_CONFIG, "safety_filter")
                  if p.name not in ("alpha", "nominal_timeout", "state_timeout")]
        yield SafetyFilterNode(parameter_overrides=params + [
            Parameter("alpha", value=ALPHA), Parameter("nominal_timeout", value=0.0),
            Parameter("state_timeout", value=60.0)])
        yield rclpy.create_node("record_params_helper")

    with spun_nodes(make, HANG_S) as ((node, helper), spin_until):
        io = {"node": node, "helper": helper, "spin_until": spin_until, "cmds": [], "answers": 0,
              "state": helper.create_publisher(JointState, "/state", 10),
              "obstacles": helper.create_publisher(PointCloud2, "/obstacles", 10),
              "nominal": helper.create_publisher(Float64MultiArray, "/nominal_cmd", 10)}
        helper.create_subscription(Float64MultiArray, "/cmd", lambda m: io["cmds"].append(list(m.data)), 50)

        def on_diag(msg):
            io["answers"] += sum(1 for s in msg.status if s.hardware_id == "/safety_filter"
                                 and any(kv.key == "cmd" and kv.value != "n/a" for kv in s.values))
        helper.create_subscription(DiagnosticArray, "/diagnostics", on_diag, 200)
        yield io


def test_recorded_parameters_are_the_nodes_and_replay_uses_them(filter_node, tmp_path, capsys):
    io, spin_until = filter_node, filter_node["spin_until"]
    node, helper = io["node"], io["helper"]
    bag = tmp_path / "run.mcap"
    proc = _recorder(bag)

    def alive(cond):
        def check():
            if proc.poll() is not None:
                raise AssertionError(f"plcbf-record exited ({proc.returncode}): {proc.stderr.read()}")
            return cond()
        return check

    try:
        # the node answers its parameter services only while this process spins it
        spin_until(alive(lambda: all(io[k].get_subscription_count() >= 2 for k in ("state", "obstacles", "nominal"))
                         and node.pub_cmd.get_subscription_count() >= 2
                         and node.pub_diag.get_subscription_count() >= 2), "the recorder to subscribe")
        spin_until(alive(lambda: RUN_METADATA in _metadata(bag)), "the parameters in the file")
        for x in STATES:
            stamp = helper.get_clock().now().to_msg()
            io["state"].publish(conv.joint_state_from_state(x, ["px", "py", "vx", "vy"], stamp))
            io["obstacles"].publish(conv.obstacles_to_cloud(OBSTACLE, "map", stamp))
            rt, t, answered = node.runtime, stamp.sec + 1e-9 * stamp.nanosec, io["answers"]
            spin_until(lambda: abs((rt.state_stamp or 0) - t) < 1e-6 and abs((rt.obstacles_stamp or 0) - t) < 1e-6,
                       "the state and obstacles")
            io["nominal"].publish(conv.command_to_msg(U_NOM))
            spin_until(lambda: io["answers"] > answered, "the node's answer")
        spin_until(alive(lambda: _answers_on_disk(bag) >= len(STATES)), "the answers in the file")
        # a live change after the last answer: the recorder names it, the stored values stay the node's first
        reported = parameters_as_dict(node)
        assert node.set_parameters([Parameter("alpha", value=0.9)])[0].successful
        spin_until(alive(lambda: "changed_during_recording" in _metadata(bag).get(RUN_METADATA, {})),
                   "the change in the file")
        proc.send_signal(signal.SIGINT)
        out, err = proc.communicate(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
    assert proc.returncode == 0, err
    assert "stored" in err and "parameters of /safety_filter" in err, err
    assert [line for line in err.splitlines() if "warning" in line] == [
        "plcbf-record: warning: parameter alpha of /safety_filter changed during the recording (to 0.9): the bag "
        "keeps the values read at the start, commands after the change replay as differences"], err

    meta = read_metadata(bag)[RUN_METADATA]
    assert meta["source"] == "plcbf-record" and meta["node"] == "/safety_filter", meta
    assert [c["name"] for c in json.loads(meta["changed_during_recording"])] == ["alpha"]
    assert json.loads(meta["changed_during_recording"])[0]["value"] == 0.9
    expected = reported                              # the node's own view, not its services
    expected["library"] = yaml.safe_load(DI_LIBRARY.read_text())["policies"]
    del expected["library_file"]
    stored = json.loads(meta["filter_parameters"])
    assert stored == expected
    assert stored["alpha"] == ALPHA and stored["model_params"] == {"a_max": 0.5}

    # replay from the bag alone reproduces every command the node sent
    report = compare(bag, None, 1e-9)
    assert report.passed and report.compared == len(STATES), report.summary()
    assert report.parameters == ("recorded in the bag (read from node /safety_filter by plcbf-record; changed "
                                 "during the recording: alpha)")
    assert replay_cli.main([str(bag), "--check"]) == 0
    assert "parameters recorded in the bag (read from node /safety_filter" in capsys.readouterr().out

    # the stored alpha is what reproduces them: alpha 1.0, recorded or given with --params (which wins), does not
    wrong = tmp_path / "wrong_alpha.mcap"
    copy_bag(bag, wrong, metadata={RUN_METADATA: dict(meta, filter_parameters=json.dumps(dict(stored, alpha=1.0)))})
    assert not compare(wrong, None, 1e-9).passed
    assert replay_cli.main([str(bag), "--params", str(DI_CONFIG), "--check"]) == 1
    out = capsys.readouterr().out
    assert f"parameters {DI_CONFIG}" in out and "FAIL" in out


def _metadata(bag):
    try:
        return read_metadata(bag, recover=True)
    except BagError:
        return {}


def test_without_the_node_the_bag_has_no_parameters_and_a_warning(ros_isolation, tmp_path):
    bag = tmp_path / "run.mcap"
    proc = _recorder(bag, "--node", "absent_filter", "--duration", "1")
    out, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0, err
    warnings = [line for line in err.splitlines() if "warning" in line]
    assert warnings == ["plcbf-record: warning: node /absent_filter never seen: no parameters stored "
                        "(plcbf-replay needs --params)"], err
    assert RUN_METADATA not in read_metadata(bag)
    proc = _recorder(bag, "--no-params", "--duration", "0.5")
    out, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0 and "warning" not in err, err
    assert RUN_METADATA not in read_metadata(bag)
