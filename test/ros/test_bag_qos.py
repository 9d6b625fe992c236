"""The recorder stores each topic's offered QoS as rosbag2 does: channel metadata `offered_qos_profiles`
(YAML). Checked with the `rosbags` library's own parser of that field (not ours)."""
import time

import pytest

import rclpy

from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from std_msgs.msg import Float64, String  # noqa: E402

from plcbf_ros.ros.bag import read_bag, topic_counts, topic_qos  # noqa: E402
from plcbf_ros.ros.recorder import Recorder  # noqa: E402


@pytest.fixture
def recorded(tmp_path, ros_isolation):
    rclpy.init()
    pub_node = rclpy.create_node("qos_talker")
    sensor = pub_node.create_publisher(Float64, "/scan_like", QoSProfile(
        depth=5, history=HistoryPolicy.KEEP_LAST, reliability=ReliabilityPolicy.BEST_EFFORT))
    latched = pub_node.create_publisher(String, "/map_like", QoSProfile(
        depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL))
    bag = tmp_path / "qos.mcap"
    rec = Recorder(bag, {"/scan_like": Float64, "/map_like": String, "/silent": String},
                   qos_overrides={"/scan_like": QoSProfile(depth=50, reliability=ReliabilityPolicy.BEST_EFFORT)})
    try:
        deadline = time.monotonic() + 20.0
        while time.monotonic() < deadline and (rec.received["/scan_like"] < 3 or rec.received["/map_like"] < 1):
            sensor.publish(Float64(data=1.5))
            latched.publish(String(data="map"))
            for _ in range(5):              # spin_once serves one callback: let both topics through
                rclpy.spin_once(rec, timeout_sec=0.02)
    finally:
        rec.close()
        rec.destroy_node()
        pub_node.destroy_node()
        rclpy.try_shutdown()
    return bag, rec


def test_offered_qos_is_recorded_per_topic(recorded):
    from rosbags.rosbag2.metadata import parse_qos
    from rosbags.interfaces import QosDurability, QosHistory, QosReliability

    bag, rec = recorded
    assert rec.received["/scan_like"] >= 3 and rec.received["/map_like"] >= 1
    qos = topic_qos(bag)
    assert set(qos) == {"/scan_like", "/map_like"}        # /silent never published: a channel without QoS
    assert topic_counts(bag)["/silent"] == 0
    (scan,) = parse_qos(qos["/scan_like"])
    assert scan.reliability == QosReliability.BEST_EFFORT and scan.durability == QosDurability.VOLATILE
    # DDS discovery does not carry history/depth: rosbag2 records 'unknown' and 0 as well
    assert scan.history == QosHistory.UNKNOWN and scan.depth == 0
    (latch,) = parse_qos(qos["/map_like"])
    assert latch.reliability == QosReliability.RELIABLE and latch.durability == QosDurability.TRANSIENT_LOCAL
    assert [m.data for _, _, _, m in read_bag(bag, topics=["/map_like"])][:1] == ["map"]


def test_rosbags_reader_sees_the_qos(recorded):
    from rosbags.rosbag2 import Reader
    from rosbags.interfaces import QosReliability

    bag, _ = recorded
    with Reader(bag) as reader:
        ext = {c.topic: c.ext for c in reader.connections}
    assert ext["/scan_like"].offered_qos_profiles[0].reliability == QosReliability.BEST_EFFORT
    assert ext["/silent"].offered_qos_profiles == []


@pytest.mark.parametrize("scenario", ["double_integrator", "highway", "quadrotor"])
def test_golden_bags_record_the_qos_of_every_published_topic(scenario):
    """plcbf-launch's recorder: one offered profile per publisher of each topic that carried messages."""
    from pathlib import Path

    from rosbags.interfaces import QosReliability
    from rosbags.rosbag2.metadata import parse_qos

    bag = Path(__file__).resolve().parents[2] / "test" / "data" / f"{scenario}.mcap"
    counts, qos = topic_counts(bag), topic_qos(bag)
    assert set(qos) == {t for t, n in counts.items() if n > 0}
    for topic, text in qos.items():
        profiles = parse_qos(text)
        assert len(profiles) == 1, (topic, text)
        assert profiles[0].reliability in (QosReliability.RELIABLE, QosReliability.BEST_EFFORT)
    assert parse_qos(qos["/cmd"])[0].reliability == QosReliability.RELIABLE
