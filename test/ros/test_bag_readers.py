"""Our bags open in readers that are not ours: `mcap_ros2.reader` (schemas from the file) and the `rosbags`
library (its own built-in ROS 2 Jazzy message types, so our CDR must match the canonical definitions).

Counts are checked against the recorder's per-topic counts of a golden bag; one message per type is
decoded and checked against facts of the scenario (state names, input size, diagnostics keys).
"""
from collections import Counter
from pathlib import Path


DATA = Path(__file__).resolve().parents[2] / "test" / "data"
BAG = DATA / "double_integrator.mcap"
TYPES = {"/state": "sensor_msgs/msg/JointState", "/obstacles": "sensor_msgs/msg/PointCloud2",
         "/friction": "std_msgs/msg/Float64", "/nominal_cmd": "std_msgs/msg/Float64MultiArray",
         "/cmd": "std_msgs/msg/Float64MultiArray", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
         "/safety_filter/selected_policy": "std_msgs/msg/String", "/simulator/clearance": "std_msgs/msg/Float64",
         "/nominal_path": "nav_msgs/msg/Path", "/nominal_plan": "std_msgs/msg/Float64MultiArray"}


def _check_decoded(first):
    """One decoded message per type (attribute access works for both readers' message objects)."""
    assert list(first["/state"].name) == ["px", "py", "vx", "vy"] and len(first["/state"].position) == 4
    assert [f.name for f in first["/obstacles"].fields][:3] == ["x", "y", "z"]
    assert first["/obstacles"].width >= 1
    assert len(first["/cmd"].data) == 2 and all(-0.5 <= v <= 0.5 for v in first["/cmd"].data)
    keys = {kv.key for st in first["/diagnostics"].status for kv in st.values}
    assert {"status_code", "reason", "method"} <= keys
    assert first["/safety_filter/selected_policy"].data in {"nominal", "stop", "up", "down"}
    assert first["/friction"].data > 0


def _expected_counts():
    """The recorder's counts: the file's statistics, written by the mcap writer as it wrote each message."""
    from mcap.reader import make_reader

    with open(BAG, "rb") as f:
        summary = make_reader(f).get_summary()
    counts = {ch.topic: 0 for ch in summary.channels.values()}
    for cid, n in summary.statistics.channel_message_counts.items():
        counts[summary.channels[cid].topic] += n
    return counts


def test_mcap_ros2_reader():
    from mcap_ros2.reader import read_ros2_messages

    counts, first, types = Counter(), {}, {}
    for m in read_ros2_messages(str(BAG)):
        counts[m.channel.topic] += 1
        types[m.channel.topic] = m.schema.name
        first.setdefault(m.channel.topic, m.ros_msg)
    expected = _expected_counts()
    assert {t: n for t, n in expected.items() if n} == dict(counts)
    assert counts["/nominal_cmd"] >= counts["/cmd"] >= 50       # nominals before the first answer are not answered
    assert types == {t: TYPES[t] for t in counts}
    _check_decoded(first)


def test_rosbags_reader_with_its_own_jazzy_types():
    import rosbags
    from rosbags.rosbag2 import Reader
    from rosbags.typesys import Stores, get_typestore

    store = get_typestore(Stores.ROS2_JAZZY)
    first = {}
    with Reader(BAG) as reader:
        conns = {c.topic: c for c in reader.connections}
        assert {t: c.msgtype for t, c in conns.items()} == TYPES
        assert {t: c.msgcount for t, c in conns.items()} == _expected_counts()
        assert reader.message_count == sum(_expected_counts().values())
        for conn, _t, raw in reader.messages():
            if conn.topic not in first:
                first[conn.topic] = store.deserialize_cdr(raw, conn.msgtype)
    assert rosbags.__name__ == "rosbags"
    _check_decoded(first)
