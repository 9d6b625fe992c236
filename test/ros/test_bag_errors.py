"""Corrupt, truncated and foreign bags: `plcbf-replay` prints one line naming the problem, exit code 2.

Each damaged bag is made from the double-integrator golden bag (test/data), so everything but the
damage is a bag that replays identically (test_bag_golden.py).
"""
import subprocess
import sys
from pathlib import Path

import pytest


from mcap.writer import Writer  # noqa: E402

from plcbf_ros.replay import cli as replay_cli  # noqa: E402
from plcbf_ros.replay import offline as rp  # noqa: E402
from plcbf_ros.ros.bag import BagWriter, copy_bag, read_bag, read_metadata  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
GOLDEN = REPO / "test" / "data" / "double_integrator.mcap"


def _error(capsys, bag) -> str:
    assert replay_cli.main([str(bag)]) == 2
    captured = capsys.readouterr()
    assert captured.out == "" and captured.err.count("\n") == 1, captured
    assert captured.err.startswith("plcbf-replay: error: ") and "Traceback" not in captured.err
    return captured.err


def test_truncated_bag(tmp_path, capsys):
    data = GOLDEN.read_bytes()
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[: len(data) // 2])
    err = _error(capsys, cut)
    assert "cut.mcap is truncated" in err


def test_not_an_mcap_file(tmp_path, capsys):
    bag = tmp_path / "notes.mcap"
    bag.write_text("state: [1, 2, 3]\n" * 20)
    assert "notes.mcap is not an MCAP file" in _error(capsys, bag)


@pytest.mark.parametrize("topic", ["/diagnostics", "/state"])
def test_missing_topic(tmp_path, capsys, topic):
    bag = tmp_path / "partial.mcap"
    copy_bag(GOLDEN, bag, drop_topics=[topic])
    err = _error(capsys, bag)
    assert f"has no {topic} topic" in err and "/nominal_cmd" in err     # names the topic and lists those present


def test_topic_of_another_message_type(tmp_path, capsys):
    from std_msgs.msg import String

    bag = tmp_path / "other.mcap"
    copy_bag(GOLDEN, bag, drop_topics=["/state"])
    with BagWriter(tmp_path / "strings.mcap") as w:      # the same topic name, another type
        w.write_msg("/state", String(data="px=1"), 1)
    merged = tmp_path / "merged.mcap"
    with BagWriter(merged) as out:
        copy_into(out, tmp_path / "strings.mcap")
        copy_into(out, bag)
    assert {t for t, *_ in read_bag(merged, topics=["/state"])} == {"/state"}
    err = _error(capsys, merged)
    assert "topic /state is std_msgs/msg/String, expected sensor_msgs/msg/JointState" in err


def copy_into(out: BagWriter, src: Path) -> None:
    """Raw copy of ``src``'s metadata, channels and messages into an open writer (schemas verbatim)."""
    from mcap.reader import make_reader

    for name, data in read_metadata(src).items():
        out.add_metadata(name, data)
    with open(src, "rb") as f:
        for schema, channel, message in make_reader(f).iter_messages():
            out.add_topic(channel.topic, schema.name, definition=schema.data.decode())
            out.write(channel.topic, message.data, message.log_time)


def test_schema_mismatch_names_the_topic(tmp_path, capsys):
    """A /state channel whose stored schema is not the one its messages were serialized with."""
    from sensor_msgs.msg import JointState
    from rclpy.serialization import serialize_message

    bag = tmp_path / "schema.mcap"
    copy_bag(GOLDEN, bag, drop_topics=["/state"])
    state = serialize_message(JointState(name=["px", "py", "vx", "vy"], position=[0.0, 1.0, 2.0, 3.0]))
    merged = tmp_path / "mismatch.mcap"
    with BagWriter(merged) as out:
        out.add_topic("/state", "sensor_msgs/msg/JointState", definition="float64[4096] position\n")
        out.write("/state", state, 1)
        copy_into(out, bag)
    err = _error(capsys, merged)
    assert "/state message does not decode with its schema sensor_msgs/msg/JointState" in err


def test_foreign_mcap_json_channels(tmp_path, capsys):
    """An MCAP file from another tool: JSON messages on the topic names we expect."""
    bag = tmp_path / "foreign.mcap"
    with open(bag, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone-else")
        sid = w.register_schema(name="sensor_msgs/msg/JointState", encoding="jsonschema", data=b"{}")
        for topic in ("/state", "/obstacles", "/nominal_cmd", "/diagnostics"):
            cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            w.add_message(channel_id=cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    err = _error(capsys, bag)
    assert "topic /obstacles is sensor_msgs/msg/JointState, expected sensor_msgs/msg/PointCloud2" in err


def test_foreign_encoding_with_the_right_type_names(tmp_path, capsys):
    bag = tmp_path / "json.mcap"
    with open(bag, "wb") as f:
        w = Writer(f)
        w.start(profile="", library="someone-else")
        for topic, type_name in list(rp.TOPIC_TYPES.items())[:4]:
            sid = w.register_schema(name=type_name, encoding="jsonschema", data=b"{}")
            cid = w.register_channel(topic=topic, message_encoding="json", schema_id=sid)
            w.add_message(channel_id=cid, log_time=1, data=b"{}", publish_time=1)
        w.finish()
    err = _error(capsys, bag)
    assert "records no filter parameters" in err
    assert replay_cli.main([str(bag), "--params", "double_integrator.yaml"]) == 2
    err = capsys.readouterr().err
    assert err.count("\n") == 1 and "is not a ROS 2 channel" in err and "'json'" in err


def test_command_line_exit_code_and_no_traceback(tmp_path):
    """The installed entry point's path (a fresh interpreter), on a truncated bag."""
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(GOLDEN.read_bytes()[:5000])
    proc = subprocess.run([sys.executable, "-m", "plcbf_ros.replay", str(cut)], cwd=REPO,
                          capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stdout == "" and proc.stderr.count("\n") == 1 and "Traceback" not in proc.stderr
    assert "cut.mcap is truncated" in proc.stderr
