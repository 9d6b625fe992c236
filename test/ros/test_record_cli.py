"""plcbf-record (plcbf_ros/ros/record_cli.py) as a separate process, fed by publishers in this process.

SIGINT and SIGTERM close the bag and report received == written (exit 0); a SIGKILL leaves a file that
our recover path and mcap's stream reader read up to its last complete chunk (rosbags refuses it, and
reads the repaired copy). No assertion depends on speed: waits have deadlines that only bound a hang.
"""
import os
import re
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import pytest

import rclpy  # noqa: E402  (a missing rclpy fails the session: test/required_packages.py)

from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from rclpy.serialization import deserialize_message  # noqa: E402
from sensor_msgs.msg import JointState  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from plcbf_ros.ros.bag import BagError, copy_bag, read_bag, topic_counts, topic_qos, topic_types  # noqa: E402
from plcbf_ros.ros.record_cli import PLCBF_TOPICS, main, matching_qos  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
HANG_S = 30.0          # bounds a hang only


def _start(bag, *args):
    return subprocess.Popen([sys.executable, "-m", "plcbf_ros.ros.record_cli", "-o", str(bag), *args], cwd=REPO,
                            stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)


def _wait(cond, what, proc):
    deadline = time.monotonic() + HANG_S
    while not cond():
        if proc.poll() is not None:
            raise AssertionError(f"plcbf-record exited ({proc.returncode}) waiting for {what}: {proc.stderr.read()}")
        assert time.monotonic() < deadline, f"timed out after {HANG_S} s waiting for {what}"
        time.sleep(0.05)


def _on_disk(bag, topic_n):
    """Whether the (unfinished) file already holds ``n`` messages of each topic."""
    try:
        counts = topic_counts(bag, recover=True)
    except BagError:           # not even the header yet
        return False
    return all(counts.get(t, 0) >= n for t, n in topic_n.items())


def _report(stdout):
    """{topic: (received, written)} of the exit report."""
    return {m[1]: (int(m[2]), int(m[3])) for m in re.finditer(r"^\s+(\S+)\s+received (\d+)\s+written (\d+)", stdout,
                                                              re.MULTILINE)}


@pytest.mark.parametrize("signum", [signal.SIGINT, signal.SIGTERM], ids=["SIGINT", "SIGTERM"])
def test_signal_closes_the_bag_and_reports(ctx, tmp_path, signum):
    from rosbags.interfaces import QosDurability, QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    n = 40
    node = rclpy.create_node("record_cli_talker", context=ctx)
    values_topic, labels_topic = f"/rec_{signum.name.lower()}/values", f"/rec_{signum.name.lower()}/labels"
    # the labels are all published before the recorder subscribes: transient local keeps them for it
    labels = node.create_publisher(String, labels_topic, QoSProfile(
        depth=n, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    for k in range(n):
        labels.publish(String(data=f"label-{k}"))
    bag = tmp_path / "run.mcap"
    proc = _start(bag, "--topics", values_topic, labels_topic, "--flush", "0.2")
    try:
        _wait(lambda: labels.get_subscription_count() >= 1, "the recorder to subscribe the labels", proc)
        # the values publisher appears only now: found by a later poll of the graph
        values = node.create_publisher(Float64MultiArray, values_topic, QoSProfile(depth=n))
        _wait(lambda: values.get_subscription_count() >= 1, "the recorder to subscribe the values", proc)
        for k in range(n):
            values.publish(Float64MultiArray(data=[float(k), 0.5 * k]))
        _wait(lambda: _on_disk(bag, {values_topic: n, labels_topic: n}), "every message in the file", proc)
        proc.send_signal(signum)
        out, err = proc.communicate(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
    assert proc.returncode == 0, err
    assert _report(out) == {values_topic: (n, n), labels_topic: (n, n)}, out
    assert topic_counts(bag) == {values_topic: n, labels_topic: n}          # finished: no recover needed
    assert topic_types(bag) == {values_topic: "std_msgs/msg/Float64MultiArray", labels_topic: "std_msgs/msg/String"}
    assert [list(m.data) for _, _, _, m in read_bag(bag, topics=[values_topic])] == [[k, 0.5 * k] for k in range(n)]
    assert [m.data for _, _, _, m in read_bag(bag, topics=[labels_topic])] == [f"label-{k}" for k in range(n)]
    (value_qos,) = parse_qos(topic_qos(bag)[values_topic])
    (label_qos,) = parse_qos(topic_qos(bag)[labels_topic])
    assert value_qos.reliability == QosReliability.RELIABLE and value_qos.durability == QosDurability.VOLATILE
    assert label_qos.reliability == QosReliability.RELIABLE
    assert label_qos.durability == QosDurability.TRANSIENT_LOCAL


def test_sigkill_leaves_a_readable_prefix(ctx, tmp_path):
    """Default topics in a namespace; several chunks flushed while recording; killed while messages flow."""
    from mcap.exceptions import EndOfFile
    from mcap.records import Channel, Chunk, Message
    from mcap.stream_reader import StreamReader
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    before, during = 150, 100
    state_topic, cmd_topic = "/rec_kill/state", "/rec_kill/cmd"
    node = rclpy.create_node("record_kill_talker", context=ctx)
    state = node.create_publisher(JointState, state_topic, QoSProfile(depth=before + during))
    cmd = node.create_publisher(Float64MultiArray, cmd_topic, QoSProfile(depth=before + during))

    def publish(k):
        state.publish(JointState(name=["k"], position=[float(k)]))
        cmd.publish(Float64MultiArray(data=[float(k)] * 64))
        time.sleep(0.002)

    bag = tmp_path / "killed.mcap"
    proc = _start(bag, "--chunk-size", "4096", "--flush", "0.2", "--ros-args", "-r", "__ns:=/rec_kill")
    try:
        _wait(lambda: state.get_subscription_count() >= 1 and cmd.get_subscription_count() >= 1,
              "the recorder to subscribe", proc)
        for k in range(before):
            publish(k)
        # without the periodic flush the last, partly filled chunk would stay in the recorder's memory
        t_published = time.monotonic()
        _wait(lambda: _on_disk(bag, {state_topic: before, cmd_topic: before}), "the first messages on disk", proc)
        print(f"first {before} messages on disk {time.monotonic() - t_published:.2f} s after the last was published")
        for k in range(before, before + during):
            publish(k)
            if k == before + during // 2:
                proc.kill()                                          # SIGKILL while messages flow
        proc.wait(timeout=HANG_S)
    finally:
        if proc.poll() is None:
            proc.kill()
            proc.wait()
        node.destroy_node()
    assert proc.returncode == -signal.SIGKILL
    with pytest.raises(BagError, match="recover=True"):
        topic_counts(bag)

    recovered = {t: [] for t in (state_topic, cmd_topic)}
    for topic, _, _, msg in read_bag(bag, recover=True):
        recovered[topic].append(msg.position[0] if topic == state_topic else msg.data[0])
    for topic, seq in recovered.items():      # in order, no gaps, everything that was on disk before the kill
        assert seq == [float(k) for k in range(len(seq))], topic
        assert before <= len(seq) <= before + during, (topic, len(seq))

    # mcap's stream reader: the same messages, then it stops at the cut (or at the end of the last record)
    topics, streamed = {}, {t: [] for t in recovered}
    with open(bag, "rb") as f:
        with pytest.raises((EndOfFile, struct.error)):
            for record in StreamReader(f, validate_crcs=True).records:
                if isinstance(record, Channel):
                    topics[record.id] = record.topic
                elif isinstance(record, Message):
                    topic = topics[record.channel_id]
                    cls = JointState if topic == state_topic else Float64MultiArray
                    msg = deserialize_message(record.data, cls)
                    streamed[topic].append(msg.position[0] if topic == state_topic else msg.data[0])
    assert streamed == recovered
    with open(bag, "rb") as f:                # several chunks were written while recording
        chunks = []
        with pytest.raises((EndOfFile, struct.error)):
            for record in StreamReader(f, emit_chunks=True).records:
                chunks += [record] if isinstance(record, Chunk) else []
    assert len(chunks) >= 5, len(chunks)

    with pytest.raises(ReaderError):          # rosbags needs the footer
        with Reader(bag) as reader:
            list(reader.messages())
    fixed = tmp_path / "fixed.mcap"
    copy_bag(bag, fixed, recover=True)
    with Reader(fixed) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {t: len(s) for t, s in recovered.items()}


def test_duration_stops_and_lists_the_plcbf_topics(ros_isolation, tmp_path):
    bag = tmp_path / "idle.mcap"
    proc = _start(bag, "--duration", "0.5", "--ros-args", "-r", "__ns:=/rec_idle")
    out, err = proc.communicate(timeout=HANG_S)
    assert proc.returncode == 0, err
    expected = {f"/rec_idle/{t}": (0, 0) for t in PLCBF_TOPICS}
    assert _report(out) == expected
    assert out.count("(no publisher seen)") == len(PLCBF_TOPICS)
    assert topic_counts(bag) == {}                        # a finished, empty bag


def test_matching_qos_follows_the_publishers(ctx):
    node = rclpy.create_node("record_qos_probe", context=ctx)
    try:
        node.create_publisher(String, "/rec_qos/mixed", QoSProfile(depth=1, reliability=ReliabilityPolicy.BEST_EFFORT))
        node.create_publisher(String, "/rec_qos/mixed", QoSProfile(depth=1))
        node.create_publisher(String, "/rec_qos/latched", QoSProfile(
            depth=1, durability=DurabilityPolicy.TRANSIENT_LOCAL))
        mixed = matching_qos(node.get_publishers_info_by_topic("/rec_qos/mixed"))
        latched = matching_qos(node.get_publishers_info_by_topic("/rec_qos/latched"))
    finally:
        node.destroy_node()
    assert (mixed.reliability, mixed.durability) == (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE)
    assert (latched.reliability, latched.durability) == (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL)


@pytest.mark.parametrize("args, says", [
    (["-o", "{tmp}/missing/dir/run.mcap"], "cannot write bag"),
    (["-o", "{tmp}"], "Is a directory"),
    (["-o", "{tmp}/run.mcap", "--compression", "gzip"], "invalid choice: 'gzip'"),
    (["-o", "{tmp}/run.mcap", "--duration", "-1"], "must be > 0"),
    (["--topics", "/state"], "required: -o/--output"),
    (["-o", "{tmp}/run.mcap", "--topics", "bad name"], "failed to resolve name"),     # no empty bag left
])
def test_bad_arguments_are_one_line_errors(ros_isolation, tmp_path, capsys, args, says):
    argv = [a.format(tmp=tmp_path) for a in args]
    try:
        code = main(argv)
    except SystemExit as exc:
        code = exc.code
    captured = capsys.readouterr()
    assert code == 2
    assert captured.err.count("\n") == 1 and captured.err.startswith("plcbf-record: error: "), captured.err
    assert says in captured.err and "Traceback" not in captured.err
    assert not os.path.exists(tmp_path / "run.mcap")


def test_report_fails_when_a_message_was_not_written(tmp_path, capsys):
    import collections
    from types import SimpleNamespace

    from plcbf_ros.ros.record_cli import report

    rec = SimpleNamespace(received=collections.Counter({"/a": 3, "/b": 2}), written={"/a": 3, "/b": 1},
                          errors=["/b: BagError('disk full')"])
    watch = SimpleNamespace(types={"/a": "std_msgs/msg/String", "/b": "std_msgs/msg/String"}, pending={"/c": "c"},
                            unusable={})
    assert report(str(tmp_path / "none.mcap"), rec, watch, 1.0) is False
    out, err = capsys.readouterr()
    assert _report(out) == {"/a": (3, 3), "/b": (2, 1), "/c": (0, 0)}
    assert "write error: /b: BagError('disk full')" in err
    rec.written["/b"] = 2
    assert report(str(tmp_path / "none.mcap"), rec, watch, 1.0) is True
