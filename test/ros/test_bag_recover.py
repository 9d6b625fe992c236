"""Reading MCAP files whose writer never closed them (``recover=True`` in plcbf_ros/ros/bag.py).

A file is cut at many byte offsets; what our recover path reads is compared with what mcap's own
stream reader yields before it stops at the cut, and with the groups of messages the writer had
flushed (file sizes seen from outside). The default path refuses such a file, naming recover=True;
damage before the cut is still an error; rosbags refuses the cut file and reads its repaired copy.
"""
import io
import struct

import pytest
from rclpy.qos import DurabilityPolicy, QoSProfile  # noqa: E402
from rclpy.serialization import deserialize_message, serialize_message  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402

from plcbf_ros.ros.bag import (BagError, BagWriter, copy_bag, qos_yaml, read_bag, read_metadata,  # noqa: E402
                               recoverable_bytes, topic_counts, topic_qos, topic_types)

GROUPS, PER_GROUP = 6, 5
QOS = qos_yaml([QoSProfile(depth=7, durability=DurabilityPolicy.TRANSIENT_LOCAL)])   # channel metadata to keep


def _write(path, compression):
    """GROUPS x PER_GROUP messages on two topics, flush() after each group; returns the file size after
    each flush and the bytes of the unclosed file (the writer is closed afterwards)."""
    writer = BagWriter(path, compression=compression, chunk_size=1 << 30)   # chunks end only at flush()
    writer.add_topic("/label", "std_msgs/msg/String", qos=QOS)
    writer.add_topic("/value", "std_msgs/msg/Float64MultiArray")
    writer.add_metadata("run", {"scenario": "cut"})
    sizes = []
    for g in range(GROUPS):
        for i in range(g * PER_GROUP, (g + 1) * PER_GROUP):
            writer.write("/label", serialize_message(String(data=f"label-{i}" * 8)), 1000 + i)
            writer.write("/value", serialize_message(Float64MultiArray(data=[float(i)] * 16)), 1000 + i)
        assert writer.flush() is True
        sizes.append(path.stat().st_size)
    unclosed = path.read_bytes()
    writer.close()
    return sizes, unclosed


def _mcap_stream_messages(data: bytes):
    """(topic, message) pairs mcap's StreamReader yields from ``data``, and the exception it ends with."""
    from mcap.records import Channel, Message
    from mcap.stream_reader import StreamReader

    topics, out = {}, []
    try:
        for record in StreamReader(io.BytesIO(data), validate_crcs=True).records:
            if isinstance(record, Channel):
                topics[record.id] = record.topic
            elif isinstance(record, Message):
                out.append((topics[record.channel_id], record.data))
    except Exception as err:            # noqa: BLE001 - its way of ending is what is checked
        return out, err
    return out, None


def _recovered_labels(path):
    return [m.data for _, _, _, m in read_bag(path, topics=["/label"], recover=True)]


@pytest.mark.parametrize("compression", ["none", "zstd"])
def test_recover_reads_every_complete_chunk_of_a_cut_file(tmp_path, compression):
    from mcap.exceptions import EndOfFile

    sizes, data = _write(tmp_path / "full.mcap", compression)
    cut = tmp_path / "cut.mcap"
    offsets = sorted(set(range(sizes[0] - 40, len(data), 13)) | {s for s in sizes} | {s - 1 for s in sizes})
    for offset in offsets:
        cut.write_bytes(data[:offset])
        theirs, ended = _mcap_stream_messages(data[:offset])
        # mcap's stream reader yields the complete chunks, then fails at the cut
        assert isinstance(ended, (EndOfFile, struct.error)), (offset, ended)
        flushed = sum(1 for s in sizes if s <= offset)       # groups whose chunk and indexes were on disk
        labels = _recovered_labels(cut)
        assert labels == [f"label-{i}" * 8 for i in range(len(labels))], offset     # a prefix, no gaps
        assert flushed * PER_GROUP <= len(labels) <= (flushed + 1) * PER_GROUP, (offset, flushed, len(labels))
        assert labels == [deserialize_message(d, String).data for t, d in theirs if t == "/label"], offset
        counts = topic_counts(cut, recover=True)
        assert counts == {"/label": len(labels), "/value": len(labels)}, offset
        assert recoverable_bytes(cut)[1] == offset
    # at a flush point exactly, every group written by then
    cut.write_bytes(data[:sizes[2]])
    assert topic_counts(cut, recover=True) == {"/label": 3 * PER_GROUP, "/value": 3 * PER_GROUP}
    assert recoverable_bytes(cut) == (sizes[2], sizes[2])
    values = [list(m.data) for _, _, _, m in read_bag(cut, topics=["/value"], recover=True)]
    assert values == [[float(i)] * 16 for i in range(3 * PER_GROUP)]
    assert topic_qos(cut, recover=True) == {"/label": QOS}
    assert topic_types(cut, recover=True) == {"/label": "std_msgs/msg/String",
                                              "/value": "std_msgs/msg/Float64MultiArray"}
    assert read_metadata(cut, recover=True) == {"run": {"scenario": "cut"}}


def test_default_refuses_a_cut_file_and_names_recover(tmp_path):
    sizes, data = _write(tmp_path / "full.mcap", "zstd")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:sizes[3] + 10])
    for read in (lambda p: list(read_bag(p)), topic_counts, topic_qos, topic_types, read_metadata):
        with pytest.raises(BagError, match=r"cut.mcap is truncated.*recover=True"):
            read(cut)


def test_recover_on_a_finished_file_reads_as_without(tmp_path):
    _write(tmp_path / "full.mcap", "zstd")
    full = tmp_path / "full.mcap"
    assert topic_counts(full, recover=True) == topic_counts(full) == {"/label": 30, "/value": 30}
    assert _recovered_labels(full) == [m.data for _, _, _, m in read_bag(full, topics=["/label"])]
    assert recoverable_bytes(full)[0] < recoverable_bytes(full)[1]     # the summary follows the data section


def test_recover_does_not_hide_damage_before_the_cut(tmp_path):
    sizes, data = _write(tmp_path / "full.mcap", "none")
    flipped = bytearray(data[:sizes[4] + 10])
    pos = flipped.find(b"label-7label-7")             # inside the second chunk, well before the cut
    assert 0 < pos < sizes[1]
    flipped[pos] ^= 0x20                              # 'l' -> 'L': only the chunk CRC can tell
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(bytes(flipped))
    with pytest.raises(BagError, match="bad.mcap is corrupt"):
        topic_counts(bad, recover=True)
    garbage = bytearray(data[:sizes[4] + 10])
    garbage[sizes[1]] = 0x00                          # the opcode of the third chunk: not an MCAP record
    bad.write_bytes(bytes(garbage))
    with pytest.raises(BagError, match="not an MCAP record"):
        list(read_bag(bad, recover=True))


def test_rosbags_refuses_a_cut_file_and_reads_its_repaired_copy(tmp_path):
    from rosbags.rosbag2 import Reader
    from rosbags.rosbag2.errors import ReaderError

    sizes, data = _write(tmp_path / "full.mcap", "zstd")
    cut = tmp_path / "cut.mcap"
    cut.write_bytes(data[:sizes[3] + 50])
    with pytest.raises(ReaderError, match="end magic"):
        with Reader(cut) as reader:
            list(reader.messages())
    fixed = tmp_path / "fixed.mcap"
    assert copy_bag(cut, fixed, recover=True) == {"/label": 4 * PER_GROUP, "/value": 4 * PER_GROUP}
    with Reader(fixed) as reader:
        assert {c.topic: c.msgcount for c in reader.connections} == {"/label": 20, "/value": 20}
        (label_qos,) = {c.topic: c for c in reader.connections}["/label"].ext.offered_qos_profiles
        assert label_qos.depth == 7
    assert topic_qos(fixed) == {"/label": QOS}
    assert read_metadata(fixed) == {"run": {"scenario": "cut"}}


def test_flush_writes_the_open_chunk(tmp_path):
    path = tmp_path / "live.mcap"
    writer = BagWriter(path, chunk_size=1 << 30)
    writer.write_msg("/label", String(data="first"), 1)
    writer.write_msg("/label", String(data="second"), 2)
    snapshot = tmp_path / "snapshot.mcap"
    snapshot.write_bytes(path.read_bytes())
    try:                                               # before: the open chunk is in memory only
        before = topic_counts(snapshot, recover=True)
    except BagError:                                   # not even the magic on disk yet
        before = {}
    assert before.get("/label", 0) == 0
    assert writer.flush() is True
    snapshot.write_bytes(path.read_bytes())            # what a kill right now would leave
    assert _recovered_labels(snapshot) == ["first", "second"]
    writer.close()
