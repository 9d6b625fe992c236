"""geometry_msgs/Twist (and TwistStamped) <-> the unicycle model's input u = [v, omega].

A planar velocity-commanded base moves with linear.x (forward speed v) and angular.z (turn rate
omega); those two are the unicycle's inputs (models/unicycle.py) in its input order. The other four
components cannot be commanded through the model: a nonzero one is dropped and reported, so the
adapter can say so. Only message classes are imported (no node): usable from nodes, tools and tests.
"""
from __future__ import annotations

from typing import NamedTuple

import numpy as np
from geometry_msgs.msg import Twist, TwistStamped

from .conversions import MessageError, make_header

DROPPED = ("linear.y", "linear.z", "angular.x", "angular.y")


class TwistInput(NamedTuple):
    """u = [v, omega]; stamp (builtin_interfaces/Time or None for a plain Twist), frame_id, and the
    names of nonzero components that were dropped."""

    u: np.ndarray
    stamp: object
    frame_id: str
    dropped: tuple


def input_from_twist(msg) -> TwistInput:
    """[linear.x, angular.z] from a Twist or TwistStamped; MessageError 'non_finite' on NaN/inf."""
    stamped = isinstance(msg, TwistStamped)
    tw = msg.twist if stamped else msg
    u = np.array([tw.linear.x, tw.angular.z], float)
    if not np.all(np.isfinite(u)):
        bad = [n for n, v in zip(("linear.x", "angular.z"), u) if not np.isfinite(v)]
        raise MessageError("non_finite", f"twist has non-finite {', '.join(bad)}")
    others = (tw.linear.y, tw.linear.z, tw.angular.x, tw.angular.y)
    dropped = tuple(n for n, v in zip(DROPPED, others) if v != 0.0)
    return TwistInput(u, msg.header.stamp if stamped else None, msg.header.frame_id if stamped else "", dropped)


def twist_from_input(u, stamped: bool, stamp=None, frame_id: str = ""):
    """Twist (or TwistStamped with the given stamp and frame) carrying u = [v, omega]."""
    u = np.asarray(u, float).reshape(-1)
    if u.shape != (2,):
        raise MessageError("bad_size", f"unicycle command has {u.size} values, expected 2 (v, omega)")
    if not np.all(np.isfinite(u)):
        raise MessageError("non_finite", "unicycle command is not finite")
    tw = Twist()
    tw.linear.x, tw.angular.z = float(u[0]), float(u[1])
    if not stamped:
        return tw
    return TwistStamped(header=make_header(frame_id, stamp), twist=tw)
