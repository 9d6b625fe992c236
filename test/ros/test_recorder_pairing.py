"""The launcher's recorder pairs each filtered command with the nominal it answers (e2e latency)."""
import pytest

from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.ros.recorder import Recorder  # noqa: E402

MS = 1_000_000


@pytest.fixture
def recorder():
    import collections

    rec = Recorder.__new__(Recorder)           # the pairing logic only: no node, no bag
    rec.e2e_ms, rec._pending = [], collections.deque()
    return rec


def test_unanswered_nominal_does_not_shift_later_pairs(recorder):
    nominal = [(10 * MS, (1.0, 0.0)), (20 * MS, (2.0, 0.0)), (30 * MS, (3.0, 0.0))]
    recorder._pending.append(nominal[0])
    recorder._pair((1.0, 0.0), 11 * MS, 12 * MS, 100)          # answers nominal 1 after 2 ms
    recorder._pending.append(nominal[1])                          # nominal 2 is never answered
    recorder._pending.append(nominal[2])
    recorder._pair((3.0, 0.0), 31 * MS, 33 * MS, 101)          # answers nominal 3 after 3 ms
    assert recorder.e2e_ms == pytest.approx([2.0, 3.0])
    assert not recorder._pending


def test_modified_command_gives_no_sample_but_settles_the_queue(recorder):
    recorder._pending.append((10 * MS, (1.0, 0.0)))
    recorder._pair((0.5, -0.2), 11 * MS, 12 * MS, 100)         # intervention: no sure partner
    assert recorder.e2e_ms == [] and not recorder._pending
    recorder._pending.append((20 * MS, (2.0, 0.0)))
    recorder._pair((2.0, 0.0), 21 * MS, 22 * MS, 101)
    assert recorder.e2e_ms == pytest.approx([2.0])


def test_startup_answers_are_left_out(recorder):
    recorder._pending.append((10 * MS, (1.0, 0.0)))
    recorder._pair((1.0, 0.0), 11 * MS, 60 * MS, 1)             # from the start-up queue
    assert recorder.e2e_ms == []


def test_values_decoding():
    from rclpy.serialization import serialize_message

    raw = serialize_message(Float64MultiArray(data=[1.5, -2.0]))
    assert Recorder._values(raw, Float64MultiArray) == (1.5, -2.0)
    assert Recorder._values(b"garbage", Float64MultiArray) is None
