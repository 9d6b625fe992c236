"""Tests for plcbf_ros.ros.bag (MCAP writing/reading and ros2msg definitions)."""

import array
import sys

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from mcap.reader import make_reader
from nav_msgs.msg import Path as PathMsg
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from std_msgs.msg import Float64MultiArray, String
from visualization_msgs.msg import MarkerArray

from plcbf_ros.ros import bag, conversions as cv
from plcbf_ros.ros.bag import BagError, BagWriter, message_definition, read_bag, topic_counts

SEP = "=" * 80


def _msg_file(pkg, name):
    for share in bag._share_dirs(pkg):
        path = share / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text()
    raise AssertionError(f"{pkg}/{name}.msg not installed")


# ----------------------------------------------------------------- definitions

def test_point_cloud2_definition():
    text = message_definition("sensor_msgs/msg/PointCloud2")
    assert text.startswith(_msg_file("sensor_msgs", "PointCloud2"))
    lines = text.splitlines()
    for dep in ("std_msgs/Header", "sensor_msgs/PointField", "builtin_interfaces/Time"):
        assert lines.count(f"MSG: {dep}") == 1, dep
        i = lines.index(f"MSG: {dep}")
        assert lines[i - 1] == SEP
    assert lines.count(SEP) == 3
    # the dependency texts are included verbatim
    assert _msg_file("sensor_msgs", "PointField") in text
    assert _msg_file("builtin_interfaces", "Time") in text
    # depth-first: Time (a dependency of Header) comes before PointField
    assert lines.index("MSG: builtin_interfaces/Time") < lines.index("MSG: sensor_msgs/PointField")
    assert message_definition("sensor_msgs/PointCloud2") == text


def test_definition_unknown_type():
    with pytest.raises(BagError, match="NoSuchType"):
        message_definition("sensor_msgs/msg/NoSuchType")
    with pytest.raises(BagError, match="not a message type"):
        message_definition("sensor_msgs/srv/SetCameraInfo")
    with pytest.raises(BagError, match="not a message type"):
        message_definition("PointCloud2")


@pytest.fixture
def fake_prefix(tmp_path, monkeypatch):
    """A prefix with a package whose .msg files use unusual syntax."""
    msg_dir = tmp_path / "share" / "plcbf_fake_msgs" / "msg"
    msg_dir.mkdir(parents=True)
    files = {
        "Outer": ("# comment line mentioning Inner fake\n"
                  "Inner[] many  # unqualified, same package\n"
                  "Inner[<=3] bounded\n"
                  "plcbf_fake_msgs/Inner[4] fixed\n"
                  "string<=10 short_name\n"
                  "string[<=5] names\n"
                  "int8[3] triple\n"
                  "float64[] values\n"
                  "uint8 MODE_A=1\n"
                  "string GREETING=\"hi # there\"\n"
                  "std_msgs/Header header\n"
                  "Leaf leaf"),  # no trailing newline
        "Inner": "builtin_interfaces/Time t\nLeaf leaf\n",
        "Leaf": "bool flag\n",
    }
    for name, text in files.items():
        (msg_dir / f"{name}.msg").write_text(text)
    monkeypatch.setenv("AMENT_PREFIX_PATH", f"{tmp_path}:{sys.prefix}")
    bag._msg_text.cache_clear()
    message_definition.cache_clear()
    yield files
    bag._msg_text.cache_clear()
    message_definition.cache_clear()


def test_definition_recursion_each_once(fake_prefix):
    files = fake_prefix
    expected = (files["Outer"]
                + f"\n{SEP}\nMSG: plcbf_fake_msgs/Inner\n" + files["Inner"]
                + f"\n{SEP}\nMSG: builtin_interfaces/Time\n"
                + _msg_file("builtin_interfaces", "Time")
                + f"\n{SEP}\nMSG: plcbf_fake_msgs/Leaf\n" + files["Leaf"]
                + f"\n{SEP}\nMSG: std_msgs/Header\n" + _msg_file("std_msgs", "Header"))
    assert message_definition("plcbf_fake_msgs/msg/Outer") == expected


def test_fake_definition_usable_in_bag(fake_prefix, tmp_path):
    """A bag of the fake type decodes from the stored definition alone."""
    from mcap_ros2._dynamic import serialize_dynamic
    name = "plcbf_fake_msgs/msg/Outer"
    encode = serialize_dynamic(name, message_definition(name))[name]
    inner = {"t": {"sec": 5, "nanosec": 6}, "leaf": {"flag": True}}
    payload = encode({"many": [inner, inner], "bounded": [inner], "fixed": [inner] * 4,
                      "short_name": "abc", "names": ["a", "b"], "triple": [1, -2, 3],
                      "values": [0.5], "header": {"frame_id": "map"}, "leaf": {"flag": True}})
    with BagWriter(tmp_path / "fake.mcap") as writer:
        writer.add_topic("/fake", "plcbf_fake_msgs/Outer")
        writer.write("/fake", payload, 1)
    ((topic, type_name, _, msg),) = list(read_bag(tmp_path / "fake.mcap"))
    assert (topic, type_name) == ("/fake", name)
    assert [m.t.sec for m in msg.many] == [5, 5] and msg.many[1].leaf.flag is True
    assert len(msg.fixed) == 4 and list(msg.triple) == [1, -2, 3]
    assert msg.short_name == "abc" and list(msg.names) == ["a", "b"]
    assert msg.header.frame_id == "map" and msg.leaf.flag is True


# -------------------------------------------------------------------- round trip

def _sample_messages():
    rng = np.random.default_rng(7)
    names = ["px", "py", "v"]
    cloud = cv.obstacles_to_cloud(rng.normal(size=(4, 7)), "map", 11)
    diag = DiagnosticArray(status=[
        cv.diagnostic_status("plcbf/filter", "sim", 0, "ok", {"margin": 0.25, "qp_ms": [1.5, 2]}),
        cv.diagnostic_status("plcbf/input", "sim", 2, "stale", {})])
    diag.header = cv.make_header("", 12)
    markers = cv.rollout_markers(rng.normal(size=(3, 5, 2)), 1, ["a", "b", "c"], "map", 13, "r")
    joint = cv.joint_state_from_state([0.1, -0.2, 1.0], names, 14)
    joint.velocity = array.array("d", [1.0, 2.0, 3.0])
    command = cv.command_to_msg([0.3, -0.4])
    plan = cv.plan_to_msg(rng.normal(size=(5, 2)))
    text = String(data="filter active: ünïcode ok")
    path = cv.path_from_positions(rng.normal(size=(6, 3)), "odom", 15)
    return [("/obstacles", cloud), ("/diagnostics", diag), ("/rollouts", markers),
            ("/joint_states", joint), ("/cmd", command), ("/plan", plan),
            ("/status", text), ("/path", path)]


FIELD_TYPES = {
    PointCloud2: "sensor_msgs/msg/PointCloud2",
    DiagnosticArray: "diagnostic_msgs/msg/DiagnosticArray",
    MarkerArray: "visualization_msgs/msg/MarkerArray",
    JointState: "sensor_msgs/msg/JointState",
    Float64MultiArray: "std_msgs/msg/Float64MultiArray",
    String: "std_msgs/msg/String",
    PathMsg: "nav_msgs/msg/Path",
}


def _assert_same(orig, decoded, ftype="", where="msg"):
    """Field-by-field equality of an rclpy message and an mcap_ros2 decoded one."""
    if hasattr(orig, "get_fields_and_field_types"):
        for name, sub in orig.get_fields_and_field_types().items():
            _assert_same(getattr(orig, name), getattr(decoded, name), sub, f"{where}.{name}")
    elif isinstance(orig, (list, tuple, array.array, np.ndarray)):
        seq = ftype.startswith("sequence<")
        inner = ftype[len("sequence<"):-1] if seq else ftype.split("[")[0]
        assert len(orig) == len(decoded), where
        for i, (a, b) in enumerate(zip(orig, decoded)):
            _assert_same(a, b, inner, f"{where}[{i}]")
    elif isinstance(orig, bytes):  # 'octet' fields decode as int
        assert orig == (bytes([decoded]) if isinstance(decoded, int) else decoded), where
    elif ftype == "float":  # float32 on the wire
        assert np.float32(orig) == np.float32(decoded), where
    else:
        assert orig == decoded and type(orig) is type(decoded), (where, orig, decoded)


@pytest.mark.parametrize("compression", ["zstd", "lz4", "none"])
def test_bag_round_trip(tmp_path, compression):
    messages = _sample_messages()
    file = tmp_path / "run.mcap"
    with BagWriter(file, compression=compression) as writer:
        assert writer.compression == compression
        for step in range(3):
            for k, (topic, msg) in enumerate(messages):
                writer.write_msg(topic, msg, 1_000_000 * step + k)
    assert writer.counts == {topic: 3 for topic, _ in messages}
    assert topic_counts(file) == {topic: 3 for topic, _ in messages}

    originals = dict(messages)
    seen = []
    for topic, type_name, log_time, decoded in read_bag(file):
        orig = originals[topic]
        assert type_name == FIELD_TYPES[type(orig)]
        _assert_same(orig, decoded)
        seen.append((log_time, topic))
    assert len(seen) == 3 * len(messages)
    assert [t for t, _ in seen] == sorted(t for t, _ in seen)
    assert [t for _, t in seen[:len(messages)]] == [t for t, _ in messages]

    # decoded cloud is usable by the converter directly
    cloud = next(m for t, _, _, m in read_bag(file, topics=["/obstacles"]))
    np.testing.assert_array_equal(cv.obstacles_from_cloud(cloud),
                                  cv.obstacles_from_cloud(originals["/obstacles"]))


def test_bag_records_follow_ros2_profile(tmp_path):
    messages = _sample_messages()
    file = tmp_path / "profile.mcap"
    with BagWriter(file) as writer:
        for k, (topic, msg) in enumerate(messages):
            writer.write_msg(topic, msg, 100 + k, publish_time_ns=50 + k)
        writer.add_metadata("plcbf_ros", {"scenario": "corridor", "seed": 3})
    originals = dict(messages)
    with open(file, "rb") as f:
        reader = make_reader(f)
        assert reader.get_header().profile == "ros2"
        summary = reader.get_summary()
        assert len(summary.schemas) == len(FIELD_TYPES)
        for schema in summary.schemas.values():
            assert schema.encoding == "ros2msg"
            assert schema.data.decode() == message_definition(schema.name)
        assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
        for schema, channel, message in reader.iter_messages():
            orig = originals[channel.topic]
            # (bytes are not compared: rclpy/Fast-CDR leaves alignment padding uninitialised)
            assert len(message.data) == len(serialize_message(orig))
            canonical = deserialize_message(serialize_message(orig), type(orig))
            assert deserialize_message(message.data, type(orig)) == canonical
            assert message.publish_time == message.log_time - 50
        assert [(m.name, m.metadata) for m in reader.iter_metadata()] == [
            ("plcbf_ros", {"scenario": "corridor", "seed": "3"})]


def test_writer_misuse(tmp_path):
    writer = BagWriter(tmp_path / "misuse.mcap")
    with pytest.raises(BagError, match="/nope.*not registered"):
        writer.write("/nope", b"\x00\x01\x00\x00", 1)
    channel = writer.add_topic("/s", "std_msgs/String")
    assert writer.add_topic("/s", "std_msgs/msg/String") == channel
    with pytest.raises(BagError, match="already registered as std_msgs/msg/String"):
        writer.add_topic("/s", "std_msgs/msg/Float64MultiArray")
    with pytest.raises(BagError, match="not a ROS 2 message"):
        writer.write_msg("/x", object(), 1)
    writer.write("/s", serialize_message(String(data="raw")), 5)
    assert writer.counts == {"/s": 1}
    writer.close()
    writer.close()  # idempotent
    with pytest.raises(BagError, match="closed"):
        writer.write("/s", serialize_message(String()), 6)
    assert [(t, m.data) for t, _, _, m in read_bag(tmp_path / "misuse.mcap")] == [("/s", "raw")]
    with pytest.raises(BagError, match="compression"):
        BagWriter(tmp_path / "c.mcap", compression="gzip")


def test_empty_bag_is_valid(tmp_path):
    with BagWriter(tmp_path / "empty.mcap") as writer:
        writer.add_topic("/cmd", "std_msgs/msg/Float64MultiArray")
    assert list(read_bag(tmp_path / "empty.mcap")) == []
    assert topic_counts(tmp_path / "empty.mcap") == {"/cmd": 0}


# ------------------------------------------------------------------- damaged files

def _write_strings(file, compression="none"):
    with BagWriter(file, compression=compression) as writer:
        for i in range(20):
            writer.write_msg("/status", String(data=f"PAYLOAD-{i:03d}" * 20), i)
    return file.read_bytes()


@pytest.mark.parametrize("fraction", [0.0, 0.01, 0.5, 0.99])
def test_truncated_file_raises_bag_error(tmp_path, fraction):
    data = _write_strings(tmp_path / "full.mcap")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:int(len(data) * fraction)])
    with pytest.raises(BagError, match="cut.mcap"):
        list(read_bag(cut))
    with pytest.raises(BagError, match="cut.mcap"):
        topic_counts(cut)


def test_unclosed_writer_reads_as_truncated(tmp_path):
    writer = BagWriter(tmp_path / "live.mcap")
    writer.write_msg("/status", String(data="x"), 1)
    with pytest.raises(BagError, match="truncated"):
        list(read_bag(tmp_path / "live.mcap"))
    writer.close()
    assert topic_counts(tmp_path / "live.mcap") == {"/status": 1}


def test_corrupt_chunk_raises_bag_error(tmp_path):
    data = bytearray(_write_strings(tmp_path / "full.mcap"))
    pos = data.find(b"PAYLOAD-010")
    assert pos > 0
    data[pos] ^= 0x20  # 'P' -> 'p': still valid text, only the chunk CRC can tell
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(data))
    with pytest.raises(BagError, match="corrupt"):
        list(read_bag(bad))


def test_not_mcap_and_missing(tmp_path):
    junk = tmp_path / "junk.mcap"
    junk.write_bytes(b"not an mcap file at all, just text" * 4)
    with pytest.raises(BagError, match="not an MCAP file"):
        list(read_bag(junk))
    with pytest.raises(BagError, match="cannot open"):
        topic_counts(tmp_path / "missing.mcap")
