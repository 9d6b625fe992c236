"""nav_msgs/Path <-> waypoints (W, d): the nominal planner's path for the waypoint/retrace policies."""

import numpy as np
import pytest
from geometry_msgs.msg import PoseStamped
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message, serialize_message

from plcbf_ros.ros import conversions as cv
from plcbf_ros.ros.conversions import MessageError

WAYPOINTS = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.25]])


def _error(fn, *args, reason, contains=()):
    with pytest.raises(MessageError) as info:
        fn(*args)
    assert info.value.reason == reason
    for text in contains:
        assert text in str(info.value), str(info.value)
    return info.value


def test_round_trip_2d_through_cdr():
    msg = cv.path_to_msg(WAYPOINTS, "map", 2_000_000_001)
    assert msg.header.frame_id == "map" and (msg.header.stamp.sec, msg.header.stamp.nanosec) == (2, 1)
    assert len(msg.poses) == 3
    assert all(p.header.frame_id == "map" and p.pose.orientation.w == 1.0 for p in msg.poses)
    assert [p.pose.position.z for p in msg.poses] == [0.0, 0.0, 0.0]
    back = deserialize_message(serialize_message(msg), Path)
    out = cv.path_from_msg(back, 2)
    assert out.dtype == np.float64 and out.shape == (3, 2)
    np.testing.assert_array_equal(out, WAYPOINTS)       # float64 in the message: exact
    # oldest first, current target last: the order is kept
    np.testing.assert_array_equal(out[-1], WAYPOINTS[-1])


def test_round_trip_3d_and_dimension_choice():
    pts = np.array([[1.0, 2.0, 3.0], [4.0, 5.0, 6.5]])
    msg = cv.path_to_msg(pts, "odom", None)
    np.testing.assert_array_equal(cv.path_from_msg(msg, 3), pts)
    np.testing.assert_array_equal(cv.path_from_msg(msg, 2), pts[:, :2])    # x, y of a planar model


def test_empty_path():
    msg = cv.path_to_msg(np.zeros((0, 2)), "map", None)
    assert len(msg.poses) == 0
    out = cv.path_from_msg(msg, 2)
    assert out.shape == (0, 2)
    assert cv.path_from_msg(Path(), 3).shape == (0, 3)


def test_non_finite_rejected_and_named():
    msg = cv.path_to_msg(WAYPOINTS, "map", None)
    msg.poses[1].pose.position.y = float("nan")
    msg.poses[2].pose.position.x = float("inf")
    err = _error(cv.path_from_msg, msg, 2, reason="non_finite",
                 contains=("poses[1].position.y", "poses[2].position.x"))
    assert "poses[0]" not in str(err)
    # z is not part of a planar path: a NaN there is not looked at for d = 2, but is for d = 3
    msg = cv.path_to_msg(WAYPOINTS, "map", None)
    msg.poses[0].pose.position.z = float("nan")
    assert cv.path_from_msg(msg, 2).shape == (3, 2)
    _error(cv.path_from_msg, msg, 3, reason="non_finite", contains=("poses[0].position.z",))
    # and nothing non-finite is ever published
    _error(cv.path_to_msg, np.array([[0.0, np.nan]]), "map", None, reason="non_finite")


def test_pose_in_another_frame_is_a_layout_error():
    msg = cv.path_to_msg(WAYPOINTS, "map", None)
    msg.poses[2].header.frame_id = "base_link"
    _error(cv.path_from_msg, msg, 2, reason="bad_layout", contains=("[2]", "base_link", "'map'"))
    # an empty pose frame means the path's own
    msg.poses[2].header.frame_id = ""
    np.testing.assert_array_equal(cv.path_from_msg(msg, 2), WAYPOINTS)
    extra = PoseStamped()
    extra.header.frame_id = "map"
    msg.poses = list(msg.poses) + [extra]
    assert cv.path_from_msg(msg, 2).shape == (4, 2)


def test_wrong_shapes():
    for bad in (np.zeros(3), np.zeros((2, 4)), np.zeros((2, 1)), np.zeros((1, 2, 2))):
        _error(cv.path_to_msg, bad, "map", None, reason="bad_size")
    with pytest.raises(ValueError, match="2 or 3"):
        cv.path_from_msg(Path(), 12)
