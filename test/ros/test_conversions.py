"""Tests for plcbf_ros.ros.conversions (ROS message <-> numpy)."""

import array

import numpy as np
import pytest
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import Float64MultiArray, MultiArrayDimension
from visualization_msgs.msg import Marker

from plcbf_ros.ros import conversions as cv
from plcbf_ros.ros.conversions import MessageError

NAMES = ["px", "py", "theta", "v"]


def _error(fn, *args, reason, contains=(), **kwargs):
    with pytest.raises(MessageError) as info:
        fn(*args, **kwargs)
    assert info.value.reason == reason
    assert isinstance(info.value, ValueError)
    for text in contains:
        assert text in str(info.value), str(info.value)
    return info.value


# ------------------------------------------------------------------ JointState

def test_joint_state_round_trip_with_shuffled_names():
    x = np.array([1.5, -2.0, 0.25, 3.0])
    msg = cv.joint_state_from_state(x, NAMES, 1_500_000_007)
    assert list(msg.name) == NAMES
    assert (msg.header.stamp.sec, msg.header.stamp.nanosec) == (1, 500_000_007)
    order = [2, 0, 3, 1]
    shuffled = JointState(name=[NAMES[i] for i in order], position=[x[i] for i in order])
    out = cv.state_from_joint_state(shuffled, NAMES)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, x)
    # survives CDR serialization too
    again = deserialize_message(serialize_message(shuffled), JointState)
    np.testing.assert_array_equal(cv.state_from_joint_state(again, NAMES), x)


def test_joint_state_stamp_forms():
    assert cv.joint_state_from_state([0.0], ["a"], None).header.stamp == Time()
    t = Time(sec=4, nanosec=9)
    assert cv.joint_state_from_state([0.0], ["a"], t).header.stamp == t
    with pytest.raises(TypeError):
        cv.joint_state_from_state([0.0], ["a"], "now")


def test_joint_state_size_mismatch():
    msg = JointState(name=NAMES, position=[0.0, 1.0, 2.0])
    _error(cv.state_from_joint_state, msg, NAMES, reason="bad_size",
           contains=("4 names", "3 positions"))


def test_joint_state_missing_unknown_duplicate_names():
    msg = JointState(name=["px", "py", "theta", "wheel"], position=[0.0] * 4)
    err = _error(cv.state_from_joint_state, msg, NAMES, reason="bad_names",
                 contains=("missing ['v']", "unknown ['wheel']"))
    assert "duplicate" not in str(err)
    dup = JointState(name=["px", "py", "theta", "v", "py"], position=[0.0] * 5)
    _error(cv.state_from_joint_state, dup, NAMES, reason="bad_names",
           contains=("duplicate ['py']",))


def test_joint_state_allow_extra_ignores_unknown():
    msg = JointState(name=["wheel", "v", "theta", "py", "px"], position=[9.0, 4.0, 3.0, 2.0, 1.0])
    np.testing.assert_array_equal(cv.state_from_joint_state(msg, NAMES, allow_extra=True),
                                  [1.0, 2.0, 3.0, 4.0])
    _error(cv.state_from_joint_state, msg, NAMES, reason="bad_names", contains=("wheel",))


def test_joint_state_non_finite_names_fields():
    msg = JointState(name=NAMES, position=[0.0, float("nan"), 0.0, float("inf")])
    _error(cv.state_from_joint_state, msg, NAMES, reason="non_finite",
           contains=("'py'", "'v'"))
    _error(cv.joint_state_from_state, [0.0, 0.0, float("nan"), 0.0], NAMES, 0,
           reason="non_finite", contains=("'theta'",))
    _error(cv.joint_state_from_state, [0.0, 0.0], NAMES, 0, reason="bad_size")


# --------------------------------------------------------------------- commands

def test_command_round_trip_and_layout():
    msg = cv.command_to_msg(np.array([0.5, -1.25]))
    (dim,) = msg.layout.dim
    assert (dim.label, dim.size, dim.stride) == ("inputs", 2, 2)
    assert msg.layout.data_offset == 0
    out = cv.command_from_msg(msg, 2)
    assert out.dtype == np.float64
    np.testing.assert_array_equal(out, [0.5, -1.25])


def test_command_message_refilled_in_place():
    reused = cv.command_to_msg(np.zeros(2))
    msg = cv.command_to_msg(np.array([0.5, -1.25]), out=reused)
    assert msg is reused
    fresh = cv.command_to_msg(np.array([0.5, -1.25]))
    assert msg == fresh
    other = cv.command_to_msg(np.array([1.0, 2.0, 3.0]), out=reused)     # another size: a new message
    assert other is not reused and list(other.data) == [1.0, 2.0, 3.0] and other.layout.dim[0].size == 3
    with pytest.raises(cv.MessageError, match=r"u\[1\]"):
        cv.command_to_msg(np.array([0.0, np.nan]), out=reused)
    assert list(reused.data) == [0.5, -1.25]       # a refused command leaves the message as it was


def test_command_accepts_empty_layout():
    np.testing.assert_array_equal(cv.command_from_msg(Float64MultiArray(data=[1.0, 2.0]), 2),
                                  [1.0, 2.0])


def test_command_errors():
    _error(cv.command_from_msg, Float64MultiArray(data=[1.0, 2.0, 3.0]), 2,
           reason="bad_size", contains=("3 values", "expected 2"))
    msg = cv.command_to_msg([1.0, 2.0])
    msg.layout.dim[0].size = 3
    _error(cv.command_from_msg, msg, 2, reason="bad_layout", contains=("size 3",))
    msg = Float64MultiArray(data=[1.0, float("nan")])
    _error(cv.command_from_msg, msg, 2, reason="non_finite", contains=("u[1]",))
    _error(cv.command_to_msg, [float("inf"), 0.0], reason="non_finite", contains=("u[0]",))


# ------------------------------------------------------------------------ plans

def test_plan_round_trip():
    plan = np.arange(12, dtype=float).reshape(6, 2) / 7.0
    msg = cv.plan_to_msg(plan)
    rows, cols = msg.layout.dim
    assert (rows.label, rows.size, rows.stride) == ("steps", 6, 12)
    assert (cols.label, cols.size, cols.stride) == ("inputs", 2, 2)
    again = deserialize_message(serialize_message(msg), Float64MultiArray)
    np.testing.assert_array_equal(cv.plan_from_msg(again, 2), plan)


def test_plan_honours_data_offset():
    msg = cv.plan_to_msg([[1.0, 2.0], [3.0, 4.0]])
    msg.layout.data_offset = 3
    msg.data = array.array("d", [-9.0, -9.0, -9.0, 1.0, 2.0, 3.0, 4.0])
    np.testing.assert_array_equal(cv.plan_from_msg(msg, 2), [[1.0, 2.0], [3.0, 4.0]])


def _plan_msg(dims, data):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=label, size=size, stride=stride)
                      for label, size, stride in dims]
    return msg


def test_plan_errors():
    _error(cv.plan_from_msg, cv.command_to_msg([1.0, 2.0]), 2, reason="bad_layout",
           contains=("1 dims",))
    swapped = _plan_msg([("inputs", 2, 4), ("steps", 2, 2)], [0.0] * 4)
    _error(cv.plan_from_msg, swapped, 2, reason="bad_layout", contains=("labels",))
    _error(cv.plan_from_msg, cv.plan_to_msg(np.zeros((3, 2))), 3, reason="bad_size",
           contains=("2 inputs", "expected 3"))
    for dims in ([("steps", 2, 4), ("inputs", 2, 1)], [("steps", 2, 2), ("inputs", 2, 2)]):
        _error(cv.plan_from_msg, _plan_msg(dims, [0.0] * 4), 2, reason="bad_layout",
               contains=("strides", "expected (4, 2)"))
    short = _plan_msg([("steps", 3, 6), ("inputs", 2, 2)], [0.0] * 5)
    _error(cv.plan_from_msg, short, 2, reason="bad_size", contains=("5 values",))
    empty = _plan_msg([("steps", 0, 0), ("inputs", 2, 2)], [])
    _error(cv.plan_from_msg, empty, 2, reason="bad_size", contains=("no steps",))
    nan = _plan_msg([("steps", 3, 6), ("inputs", 2, 2)], [0.0] * 5 + [float("nan")])
    _error(cv.plan_from_msg, nan, 2, reason="non_finite", contains=("plan[2, 1]",))
    _error(cv.plan_to_msg, np.zeros(4), reason="bad_size")


# ----------------------------------------------------------------- point clouds

def _obstacles(n=5, seed=0):
    rng = np.random.default_rng(seed)
    obs = rng.normal(size=(n, 7))
    obs[:, 6] = np.abs(obs[:, 6]) + 0.1
    return obs


def _cloud(obs, layout, point_step, big_endian=False, height=1, row_pad=0):
    """Independent PointCloud2 builder: layout = [(name, offset, datatype)]."""
    codes = {PointField.FLOAT32: "f4", PointField.FLOAT64: "f8", PointField.UINT32: "u4",
             PointField.INT32: "i4"}
    endian = ">" if big_endian else "<"
    dtype = np.dtype({"names": [n for n, _, _ in layout],
                      "formats": [endian + codes[d] for _, _, d in layout],
                      "offsets": [o for _, o, _ in layout], "itemsize": point_step})
    width = len(obs) // height
    recs = np.zeros(len(obs), dtype=dtype)
    for name, _, _ in layout:
        if name in cv.OBSTACLE_FIELDS:
            recs[name] = obs[:, cv.OBSTACLE_FIELDS.index(name)]
        else:
            recs[name] = 77
    rows = [recs[r * width:(r + 1) * width].tobytes() + bytes(row_pad) for r in range(height)]
    return PointCloud2(
        height=height, width=width, is_bigendian=big_endian, point_step=point_step,
        row_step=width * point_step + row_pad, is_dense=True, data=b"".join(rows),
        fields=[PointField(name=n, offset=o, datatype=d, count=1) for n, o, d in layout])


def test_cloud_round_trip_float32():
    obs = _obstacles()
    msg = cv.obstacles_to_cloud(obs, "map", 42)
    assert [f.name for f in msg.fields] == list(cv.OBSTACLE_FIELDS)
    assert all(f.datatype == PointField.FLOAT32 and f.count == 1 for f in msg.fields)
    assert (msg.point_step, msg.row_step, msg.height, msg.width) == (28, 28 * 5, 1, 5)
    assert msg.is_dense and not msg.is_bigendian and msg.header.frame_id == "map"
    again = deserialize_message(serialize_message(msg), PointCloud2)
    out = cv.obstacles_from_cloud(again)
    assert out.dtype == np.float64 and out.shape == (5, 7)
    np.testing.assert_array_equal(out, obs.astype(np.float32).astype(np.float64))


def test_cloud_float64_reordered_with_extra_fields():
    obs = _obstacles(seed=1)
    F64, U32 = PointField.FLOAT64, PointField.UINT32
    layout = [("radius", 0, F64), ("intensity", 8, U32), ("vz", 12, F64), ("x", 20, F64),
              ("y", 28, F64), ("z", 36, F64), ("vy", 44, F64), ("vx", 52, F64),
              ("ring", 60, U32)]
    out = cv.obstacles_from_cloud(_cloud(obs, layout, point_step=64))
    np.testing.assert_array_equal(out, obs)  # float64 fields: exact


def test_cloud_big_endian_mixed_types_and_row_padding():
    obs = _obstacles(n=6, seed=2)
    F32, F64 = PointField.FLOAT32, PointField.FLOAT64
    layout = [("x", 0, F64), ("y", 8, F64), ("z", 16, F32), ("vx", 20, F32),
              ("vy", 24, F32), ("vz", 28, F32), ("radius", 32, F64)]
    msg = _cloud(obs, layout, point_step=48, big_endian=True, height=2, row_pad=8)
    out = cv.obstacles_from_cloud(msg)
    expected = obs.copy()
    expected[:, 2:6] = obs[:, 2:6].astype(np.float32)
    np.testing.assert_array_equal(out, expected)


def test_cloud_empty():
    msg = cv.obstacles_to_cloud(np.zeros((0, 7)), "map", 0)
    assert msg.width == 0 and len(msg.data) == 0
    assert cv.obstacles_from_cloud(msg).shape == (0, 7)


@pytest.mark.parametrize("cloud", [
    PointCloud2(),                                                         # the default: no fields at all
    PointCloud2(height=1, width=0, fields=[PointField(name="x", offset=0, datatype=PointField.UINT8, count=1)],
                point_step=1),                                             # fields of another layout
    PointCloud2(height=0, width=3, point_step=28, row_step=84),            # 0 rows x 3
], ids=["default", "other_fields", "zero_height"])
def test_cloud_without_points_is_no_obstacles_whatever_its_fields(cloud):
    again = deserialize_message(serialize_message(cloud), PointCloud2)
    out = cv.obstacles_from_cloud(again)
    assert out.shape == (0, 7) and out.dtype == np.float64


def test_cloud_missing_fields_named():
    layout = [("x", 0, PointField.FLOAT32), ("y", 4, PointField.FLOAT32),
              ("z", 8, PointField.FLOAT32), ("vx", 12, PointField.FLOAT32),
              ("vy", 16, PointField.FLOAT32)]
    msg = _cloud(_obstacles(), layout, point_step=20)
    _error(cv.obstacles_from_cloud, msg, reason="bad_cloud", contains=("'vz'", "'radius'"))


def test_cloud_layout_errors():
    good = cv.obstacles_to_cloud(_obstacles(), "map", 0)

    def variant(**changes):
        msg = deserialize_message(serialize_message(good), PointCloud2)
        for key, value in changes.items():
            setattr(msg, key, value)
        return msg

    fields = list(good.fields)
    fields[6] = PointField(name="radius", offset=24, datatype=PointField.INT32, count=1)
    _error(cv.obstacles_from_cloud, variant(fields=fields), reason="bad_cloud",
           contains=("'radius'", "datatype 5"))
    _error(cv.obstacles_from_cloud, variant(fields=fields[:6] + [fields[0], good.fields[6]]),
           reason="bad_cloud", contains=("repeats", "'x'"))
    _error(cv.obstacles_from_cloud, variant(point_step=24, row_step=24 * 5), reason="bad_cloud",
           contains=("'radius'", "point_step 24"))
    _error(cv.obstacles_from_cloud, variant(data=bytes(good.data)[:-1]), reason="bad_cloud",
           contains=("139 bytes",))
    _error(cv.obstacles_from_cloud, variant(row_step=100), reason="bad_cloud",
           contains=("row_step 100",))


def test_cloud_non_finite():
    obs = _obstacles()
    obs[3, 3] = np.nan
    layout = [(n, 8 * i, PointField.FLOAT64) for i, n in enumerate(cv.OBSTACLE_FIELDS)]
    _error(cv.obstacles_from_cloud, _cloud(obs, layout, point_step=56), reason="non_finite",
           contains=("'vx'",))
    big = _obstacles()
    big[0, 6] = 1e300  # overflows float32
    _error(cv.obstacles_to_cloud, big, "map", 0, reason="non_finite", contains=("'radius'",))
    _error(cv.obstacles_to_cloud, np.zeros((3, 6)), "map", 0, reason="bad_size")


# ------------------------------------------------------------------ diagnostics

def test_diagnostic_status_values():
    status = cv.diagnostic_status("filter", "robot1", 1, "slow", {
        "margin": 0.1 + 0.2, "gains": [1, 2.5, np.float64(1 / 3)], "ok": True, "n": np.int64(7),
        "h": np.array([0.5, 1.0]), "f32": np.float32(0.1), "mode": "qp"})
    assert status.level == DiagnosticStatus.WARN
    assert (status.name, status.hardware_id, status.message) == ("filter", "robot1", "slow")
    values = {kv.key: kv.value for kv in status.values}
    assert values == {"margin": "0.30000000000000004", "gains": "1,2.5,0.3333333333333333",
                      "ok": "True", "n": "7", "h": "0.5,1.0", "f32": "0.1", "mode": "qp"}
    assert [kv.key for kv in status.values][0] == "margin"
    assert cv.diagnostic_status("a", "b", DiagnosticStatus.ERROR, "", {}).level == b"\x02"
    for bad in (4, -1, "OK", True):
        with pytest.raises(ValueError):
            cv.diagnostic_status("a", "b", bad, "", {})


# ---------------------------------------------------------------- visualisation

def test_path_from_positions():
    path = cv.path_from_positions(np.array([[0.0, 1.0], [2.0, 3.0], [4.0, 5.0]]), "odom", 7)
    assert path.header.frame_id == "odom" and path.header.stamp.nanosec == 7
    assert len(path.poses) == 3
    p = path.poses[2]
    assert (p.pose.position.x, p.pose.position.y, p.pose.position.z) == (4.0, 5.0, 0.0)
    assert p.pose.orientation.w == 1.0 and p.header.frame_id == "odom"
    path3 = cv.path_from_positions([[1.0, 2.0, 3.0]], "odom", 0)
    assert path3.poses[0].pose.position.z == 3.0
    _error(cv.path_from_positions, np.zeros((3, 4)), "odom", 0, reason="bad_size")
    _error(cv.path_from_positions, [[0.0, np.inf]], "odom", 0, reason="non_finite",
           contains=("'y'",))


def test_rollout_markers():
    rollouts = np.random.default_rng(3).normal(size=(4, 10, 2))
    names = ["brake", "left", "right", "straight"]
    arr = cv.rollout_markers(rollouts, 2, names, "map", 5, "plcbf")
    assert [m.id for m in arr.markers] == [0, 1, 2, 3]
    assert all(m.action == Marker.ADD and m.type == Marker.LINE_STRIP for m in arr.markers)
    assert all(m.ns == "plcbf" and m.header.frame_id == "map" for m in arr.markers)
    chosen, other = arr.markers[2], arr.markers[0]
    assert chosen.scale.x > other.scale.x
    assert chosen.color.g > 0.5 and chosen.color.r < 0.5 and chosen.color.b < 0.5
    assert other.color.r == other.color.g == other.color.b
    assert [m.text for m in arr.markers] == names
    pts = [(q.x, q.y, q.z) for q in arr.markers[1].points]
    np.testing.assert_array_equal(np.array(pts)[:, :2], rollouts[1])
    assert all(z == 0.0 for _, _, z in pts)
    none = cv.rollout_markers(rollouts, None, None, "map", 5, "plcbf")
    assert len({m.scale.x for m in none.markers}) == 1
    _error(cv.rollout_markers, rollouts, 0, names[:3], "map", 0, "n", reason="bad_size")
    with pytest.raises(ValueError):
        cv.rollout_markers(rollouts, 4, names, "map", 0, "n")
    bad = rollouts.copy()
    bad[1, 5, 0] = np.nan
    _error(cv.rollout_markers, bad, 0, names, "map", 0, "n", reason="non_finite",
           contains=("'left'",))


def test_sensing_disk_marker():
    m = cv.sensing_disk_marker([1.0, -2.0, 3.0], 13.0, "odom", 5)
    assert m.type == Marker.LINE_STRIP and m.ns == "sensing" and m.id == 0 and m.header.frame_id == "odom"
    pts = np.array([(q.x, q.y, q.z) for q in m.points])
    np.testing.assert_allclose(np.hypot(pts[:, 0] - 1.0, pts[:, 1] + 2.0), 13.0, atol=1e-9)
    np.testing.assert_array_equal(pts[:, 2], 3.0)                  # horizontal, at the centre's height
    np.testing.assert_allclose(pts[0], pts[-1], atol=1e-9)          # closed
    assert cv.sensing_disk_marker([0.0, 0.0], 1.0, "map", 0).points[0].z == 0.0
    _error(cv.sensing_disk_marker, [0.0, np.nan], 1.0, "map", 0, reason="non_finite")
    _error(cv.sensing_disk_marker, [0.0, 0.0], 0.0, "map", 0, reason="non_finite")
