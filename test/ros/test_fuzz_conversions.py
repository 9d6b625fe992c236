"""Property-based tests of the message converters (hypothesis, issue 15): for any message of the right
type (random names, sizes, layouts, field tables, byte buffers, NaN/inf, huge values) a converter
returns a finite array of the documented shape or raises MessageError; nothing else escapes. Valid
messages round-trip to the values they were built from (an independent construction of the bytes).
"""
import array
import os
import struct

import numpy as np
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st


from nav_msgs.msg import Path  # noqa: E402
from geometry_msgs.msg import PoseStamped  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Float64MultiArray, MultiArrayDimension  # noqa: E402

from plcbf_ros.ros import conversions as conv  # noqa: E402
from plcbf_ros.ros.conversions import OBSTACLE_FIELDS, MessageError  # noqa: E402

settings.register_profile("conv_ci", max_examples=300, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow])
settings.register_profile("conv_long", max_examples=20000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow])
settings.load_profile("conv_long" if os.environ.get("HYPOTHESIS_PROFILE") == "long" else "conv_ci")

FLOAT = st.one_of(st.floats(allow_nan=True, allow_infinity=True, width=64),
                  st.sampled_from([0.0, 1e300, -1e300, float("nan")]))
NAMES = ["px", "py", "vx", "vy"]


@given(names=st.lists(st.sampled_from(NAMES + ["yaw", "", "px "]), max_size=6),
       values=st.lists(FLOAT, max_size=6))
def test_joint_state_gives_the_named_values_or_a_message_error(names, values):
    msg = JointState(name=names, position=values)
    try:
        x = conv.state_from_joint_state(msg, NAMES)
    except MessageError as exc:
        assert exc.reason in ("bad_size", "bad_names", "non_finite")
        return
    assert x.shape == (4,) and np.all(np.isfinite(x))
    assert sorted(names) == sorted(NAMES) and len(names) == len(values)
    np.testing.assert_array_equal(x, [values[names.index(n)] for n in NAMES])


FIELD = st.builds(lambda name, off, dt, cnt: PointField(name=name, offset=off, datatype=dt, count=cnt),
                  st.sampled_from(list(OBSTACLE_FIELDS) + ["intensity", "rgb"]), st.integers(0, 64),
                  st.integers(0, 9), st.integers(0, 2))


@given(fields=st.lists(FIELD, max_size=9), width=st.integers(0, 4), height=st.integers(0, 3),
       point_step=st.integers(0, 72), extra_row=st.integers(0, 8), data=st.binary(max_size=400),
       big=st.booleans())
def test_arbitrary_clouds_give_obstacles_or_a_message_error(fields, width, height, point_step, extra_row, data, big):
    msg = PointCloud2(fields=fields, width=width, height=height, point_step=point_step,
                      row_step=width * point_step + extra_row, data=array.array("B", data), is_bigendian=big)
    try:
        obs = conv.obstacles_from_cloud(msg)
    except MessageError as exc:
        assert exc.reason in ("bad_cloud", "non_finite")
        return
    assert obs.ndim == 2 and obs.shape[1] == 7 and np.all(np.isfinite(obs))
    assert obs.shape[0] == width * height


@given(rows=st.lists(st.tuples(*[st.floats(-1e6, 1e6, width=32)] * 7), max_size=6),
       double=st.booleans(), pad=st.integers(0, 12), big=st.booleans())
def test_valid_clouds_round_trip(rows, double, pad, big):
    """Bytes built here with struct (float32 or float64 fields, padded points, either endianness)."""
    size = 8 if double else 4
    step = 7 * size + pad
    fmt = (">" if big else "<") + ("d" if double else "f")
    data = bytearray()
    for r in rows:
        for v in r:
            data += struct.pack(fmt, v)
        data += bytes(pad)
    fields = [PointField(name=n, offset=i * size, datatype=PointField.FLOAT64 if double else PointField.FLOAT32,
                         count=1) for i, n in enumerate(OBSTACLE_FIELDS)]
    msg = PointCloud2(fields=fields, width=len(rows), height=1, point_step=step, row_step=step * len(rows),
                      data=array.array("B", bytes(data)), is_bigendian=big)
    obs = conv.obstacles_from_cloud(msg)
    np.testing.assert_array_equal(obs, np.array(rows, float).reshape(-1, 7))


@given(data=st.lists(FLOAT, max_size=5), dims=st.lists(st.integers(0, 5), max_size=3), offset=st.integers(0, 2))
def test_commands_and_plans_are_the_data_or_a_message_error(data, dims, offset):
    msg = Float64MultiArray(data=data)
    msg.layout.dim = [MultiArrayDimension(label=f"d{i}", size=s, stride=s) for i, s in enumerate(dims)]
    msg.layout.data_offset = offset
    for convert, m in ((conv.command_from_msg, 2), (conv.plan_from_msg, 2)):
        try:
            out = convert(msg, m)
        except MessageError as exc:
            assert exc.reason in ("bad_size", "bad_layout", "non_finite")
            continue
        assert np.all(np.isfinite(out)) and out.shape[-1] == m
        np.testing.assert_array_equal(np.ravel(out), np.asarray(data, float)[: out.size])


@given(points=st.lists(st.tuples(FLOAT, FLOAT, FLOAT), max_size=5), d=st.sampled_from([2, 3]))
def test_paths_are_the_positions_or_a_message_error(points, d):
    msg = Path()
    for x, y, z in points:
        p = PoseStamped()
        p.pose.position.x, p.pose.position.y, p.pose.position.z = x, y, z
        msg.poses.append(p)
    try:
        out = conv.path_from_msg(msg, d)
    except MessageError as exc:
        assert exc.reason in ("bad_size", "non_finite")
        return
    assert out.shape == (len(points), d) and np.all(np.isfinite(out))
    np.testing.assert_array_equal(out, np.array(points, float).reshape(-1, 3)[:, :d])
