"""Conversions between ROS 2 messages and numpy arrays.

Only message classes are imported here (no node, no ``rclpy.init``), so the
functions can be used from nodes, offline tools and tests alike.

Incoming messages are validated; anything malformed raises
:class:`MessageError`, whose ``reason`` is a short code:

``bad_names``   JointState names missing / unknown / duplicated
``bad_size``    array length or shape does not match what the model expects
``bad_layout``  Float64MultiArray layout inconsistent with the data
``bad_cloud``   PointCloud2 lacks fields or its layout is inconsistent
``non_finite``  NaN or inf values (the message names the offending fields)

Outgoing converters refuse non-finite values too: publishing a NaN command or
obstacle is never what a safety filter wants.

Stamps (``stamp`` arguments) may be a ``builtin_interfaces/Time``, anything
with ``to_msg()`` (``rclpy.time.Time``), an integer number of nanoseconds, or
``None`` (zero).
"""

from __future__ import annotations

import array
from collections import Counter
from typing import Mapping, Optional, Sequence

import numpy as np
from builtin_interfaces.msg import Time
from diagnostic_msgs.msg import DiagnosticStatus, KeyValue
from geometry_msgs.msg import Point, PoseStamped
from nav_msgs.msg import Path
from sensor_msgs.msg import JointState, PointCloud2, PointField
from std_msgs.msg import ColorRGBA, Float64MultiArray, Header, MultiArrayDimension
from visualization_msgs.msg import Marker, MarkerArray

#: PointCloud2 field names of one obstacle, in the column order of the (M, 7) array.
OBSTACLE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "radius")

#: Marker appearance for the selected policy and the others.
SELECTED_WIDTH = 0.05
OTHER_WIDTH = 0.015
SELECTED_COLOR = (0.125, 0.875, 0.125, 1.0)  # exact in float32, so
OTHER_COLOR = (0.625, 0.625, 0.625, 0.625)   # markers survive a CDR round trip unchanged

_FIELD_DTYPES = {PointField.FLOAT32: "f4", PointField.FLOAT64: "f8"}
_MAX_LISTED = 5


class MessageError(ValueError):
    """A ROS message (or array) that cannot be converted; ``reason`` is a short code."""

    def __init__(self, reason: str, detail: str):
        super().__init__(f"{reason}: {detail}")
        self.reason = reason
        self.detail = detail


def _listing(items) -> str:
    items = list(items)
    shown = ", ".join(repr(i) for i in items[:_MAX_LISTED])
    if len(items) > _MAX_LISTED:
        shown += f", ... ({len(items)} total)"
    return "[" + shown + "]"


def _input_labels(m: int) -> list:
    return [f"u[{j}]" for j in range(m)]


def _check_finite(values: np.ndarray, labels, what: str) -> None:
    """Raise ``non_finite`` naming the labels of the columns holding NaN/inf.

    ``labels``: a sequence, or a function returning one (built only when something is wrong).
    """
    finite = np.isfinite(values)
    if finite.all():
        return
    if callable(labels):
        labels = labels()
    if values.ndim == 1:
        bad = [labels[i] for i in np.flatnonzero(~finite)]
    else:
        bad = [labels[j] for j in np.flatnonzero(~finite.all(axis=0))]
    raise MessageError("non_finite", f"{what} has non-finite values in {_listing(bad)}")


def to_time_msg(stamp) -> Time:
    """Normalise a stamp (Time, rclpy Time, int nanoseconds or None) to ``Time``."""
    if stamp is None:
        return Time()
    if isinstance(stamp, Time):
        return Time(sec=stamp.sec, nanosec=stamp.nanosec)
    if hasattr(stamp, "to_msg"):
        return stamp.to_msg()
    if isinstance(stamp, (int, np.integer)) and not isinstance(stamp, bool):
        sec, nanosec = divmod(int(stamp), 1_000_000_000)
        return Time(sec=sec, nanosec=nanosec)
    raise TypeError(f"unsupported stamp type {type(stamp).__name__}")


def make_header(frame_id: str, stamp) -> Header:
    """A ``std_msgs/Header`` with the given frame and stamp."""
    return Header(frame_id=str(frame_id), stamp=to_time_msg(stamp))


def _float_array(values: np.ndarray) -> array.array:
    out = array.array("d")
    out.frombytes(np.ascontiguousarray(values, dtype=np.float64).tobytes())
    return out


def _as_float64(data) -> np.ndarray:
    return np.asarray(data, dtype=np.float64).reshape(-1)


# --------------------------------------------------------------------------- JointState

def state_from_joint_state(msg: JointState, state_names: Sequence[str], *,
                           allow_extra: bool = False) -> np.ndarray:
    """Positions of ``msg`` reordered into ``state_names`` order (float64).

    ``msg.name`` may be in any order.  Names the model lacks are an error
    unless ``allow_extra`` is set (then they are ignored).
    """
    state_names = list(state_names)
    if len(set(state_names)) != len(state_names):
        raise ValueError(f"state_names has duplicates: {state_names}")
    names = list(msg.name)
    positions = _as_float64(msg.position)
    if len(names) != len(positions):
        raise MessageError(
            "bad_size", f"JointState has {len(names)} names but {len(positions)} positions")
    duplicate = sorted(n for n, c in Counter(names).items() if c > 1)
    known = set(state_names)
    index = {n: i for i, n in enumerate(names)}
    missing = [n for n in state_names if n not in index]
    unknown = [] if allow_extra else [n for n in names if n not in known]
    if duplicate or missing or unknown:
        parts = []
        if missing:
            parts.append(f"missing {_listing(missing)}")
        if unknown:
            parts.append(f"unknown {_listing(unknown)}")
        if duplicate:
            parts.append(f"duplicate {_listing(duplicate)}")
        raise MessageError("bad_names", "JointState names: " + "; ".join(parts))
    x = positions[[index[n] for n in state_names]]
    _check_finite(x, state_names, "JointState position")
    return x


def joint_state_from_state(x, state_names: Sequence[str], stamp, frame_id: str = "") -> JointState:
    """A JointState carrying ``x`` as positions of ``state_names``."""
    x = _as_float64(x)
    state_names = [str(n) for n in state_names]
    if len(x) != len(state_names):
        raise MessageError("bad_size", f"state has {len(x)} values for {len(state_names)} names")
    _check_finite(x, state_names, "state")
    return JointState(header=make_header(frame_id, stamp), name=state_names,
                      position=_float_array(x))


# --------------------------------------------------------------- Float64MultiArray

def command_from_msg(msg: Float64MultiArray, m: int) -> np.ndarray:
    """Input vector (m,) from a forward-command style Float64MultiArray.

    An empty layout is accepted (what ``ros2 topic pub`` sends); a given layout
    must have one dimension of size ``m`` and no data offset.
    """
    data = _as_float64(msg.data)
    if len(data) != m:
        raise MessageError("bad_size", f"command has {len(data)} values, expected {m}")
    dims = list(msg.layout.dim)
    if len(dims) > 1:
        raise MessageError("bad_layout", f"command layout has {len(dims)} dims, expected 1")
    if dims and dims[0].size != m:
        raise MessageError("bad_layout", f"command layout dim size {dims[0].size}, expected {m}")
    if msg.layout.data_offset != 0:
        raise MessageError("bad_layout", f"command data_offset {msg.layout.data_offset} != 0")
    _check_finite(data, lambda: _input_labels(m), "command")
    return data


def command_to_msg(u, out: Optional[Float64MultiArray] = None) -> Float64MultiArray:
    """Float64MultiArray with one dim labelled 'inputs' (size m, stride m).

    ``out``: a message made by this function for the same m, refilled in place (a publisher that
    sends one command per control period need not build a message each time; publish() copies).
    """
    u = _as_float64(u)
    m = len(u)
    _check_finite(u, lambda: _input_labels(m), "command")
    if out is not None and len(out.layout.dim) == 1 and out.layout.dim[0].size == m:
        out.data = _float_array(u)
        return out
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="inputs", size=m, stride=m)]
    msg.data = _float_array(u)
    return msg


def plan_from_msg(msg: Float64MultiArray, m: int) -> np.ndarray:
    """Input plan (K, m) from a 2-dim ('steps', 'inputs') row-major Float64MultiArray."""
    dims = list(msg.layout.dim)
    if len(dims) != 2:
        raise MessageError("bad_layout", f"plan layout has {len(dims)} dims, expected 2 "
                                         "('steps', 'inputs')")
    labels = (dims[0].label, dims[1].label)
    if labels != ("steps", "inputs"):
        raise MessageError("bad_layout", f"plan layout labels {labels}, expected "
                                         "('steps', 'inputs')")
    k, cols = int(dims[0].size), int(dims[1].size)
    if cols != m:
        raise MessageError("bad_size", f"plan has {cols} inputs per step, expected {m}")
    if k < 1:
        raise MessageError("bad_size", "plan has no steps")
    if dims[1].stride != m or dims[0].stride != k * m:
        raise MessageError("bad_layout", f"plan strides ({dims[0].stride}, {dims[1].stride}), "
                                         f"expected ({k * m}, {m}) for row-major {k}x{m}")
    data = _as_float64(msg.data)
    offset = int(msg.layout.data_offset)
    if len(data) != offset + k * m:
        raise MessageError("bad_size", f"plan has {len(data)} values, layout needs "
                                       f"{offset} + {k}x{m} = {offset + k * m}")
    plan = data[offset:].reshape(k, m)
    if not np.isfinite(plan).all():
        bad = [f"plan[{i}, {j}]" for i, j in zip(*np.nonzero(~np.isfinite(plan)))]
        raise MessageError("non_finite", f"plan has non-finite values in {_listing(bad)}")
    return plan


def plan_to_msg(plan) -> Float64MultiArray:
    """Row-major Float64MultiArray for a (K, m) plan."""
    plan = np.asarray(plan, dtype=np.float64)
    if plan.ndim != 2 or plan.shape[0] < 1:
        raise MessageError("bad_size", f"plan must be (K>=1, m), got shape {plan.shape}")
    k, m = plan.shape
    if not np.isfinite(plan).all():
        bad = [f"plan[{i}, {j}]" for i, j in zip(*np.nonzero(~np.isfinite(plan)))]
        raise MessageError("non_finite", f"plan has non-finite values in {_listing(bad)}")
    msg = Float64MultiArray()
    msg.layout.dim = [MultiArrayDimension(label="steps", size=k, stride=k * m),
                      MultiArrayDimension(label="inputs", size=m, stride=m)]
    msg.data = _float_array(plan)
    return msg


# ---------------------------------------------------------------- nav_msgs/Path

def path_to_msg(path, frame_id: str, stamp) -> Path:
    """nav_msgs/Path of a planner's waypoints (W, 2|3), oldest first, current target last.

    Every pose carries the path's header (frame and stamp) and an identity orientation; an empty
    (0, d) path gives a Path without poses.
    """
    pts = np.asarray(path, dtype=np.float64)
    if pts.size == 0 and pts.ndim < 2:
        pts = pts.reshape(0, 2)
    if pts.ndim != 2 or pts.shape[1] not in (2, 3):
        raise MessageError("bad_size", f"path must be (W, 2|3), got shape {pts.shape}")
    return path_from_positions(pts, frame_id, stamp)


def path_from_msg(msg: Path, d: int) -> np.ndarray:
    """Waypoints (W, d) from a nav_msgs/Path: the pose positions x, y (d = 2) or x, y, z (d = 3),
    in message order (oldest first, current target last). Orientations are ignored.

    A pose whose own header names another frame than the path's is an error (``bad_layout``: the
    filter does not transform); an empty pose frame means the path's. An empty path is (0, d).
    """
    if d not in (2, 3):
        raise ValueError(f"path dimension must be 2 or 3, got {d}")
    frame = msg.header.frame_id
    poses = list(msg.poses)
    foreign = [i for i, p in enumerate(poses) if p.header.frame_id and p.header.frame_id != frame]
    if foreign:
        frames = sorted({poses[i].header.frame_id for i in foreign})
        raise MessageError("bad_layout", f"path poses {_listing(foreign)} are in frame(s) {_listing(frames)}, "
                                         f"not the path's frame {frame!r}")
    pts = np.array([(p.pose.position.x, p.pose.position.y, p.pose.position.z) for p in poses],
                   dtype=np.float64).reshape(-1, 3)[:, :d]
    if not np.isfinite(pts).all():
        axes = "xyz"
        bad = [f"poses[{i}].position.{axes[j]}" for i, j in zip(*np.nonzero(~np.isfinite(pts)))]
        raise MessageError("non_finite", f"path has non-finite values in {_listing(bad)}")
    return pts


# -------------------------------------------------------------------- PointCloud2

def obstacles_to_cloud(obs, frame_id: str, stamp) -> PointCloud2:
    """Unordered float32 cloud with fields x y z vx vy vz radius (point_step 28)."""
    obs = np.asarray(obs, dtype=np.float64)
    if obs.size == 0:
        obs = obs.reshape(0, len(OBSTACLE_FIELDS))
    if obs.ndim != 2 or obs.shape[1] != len(OBSTACLE_FIELDS):
        raise MessageError("bad_size", f"obstacles must be (M, 7), got shape {obs.shape}")
    with np.errstate(over="ignore"):
        packed = obs.astype("<f4")
    _check_finite(packed, OBSTACLE_FIELDS, "obstacles (as float32)")
    n = packed.shape[0]
    step = 4 * len(OBSTACLE_FIELDS)
    return PointCloud2(
        header=make_header(frame_id, stamp),
        height=1,
        width=n,
        fields=[PointField(name=name, offset=4 * i, datatype=PointField.FLOAT32, count=1)
                for i, name in enumerate(OBSTACLE_FIELDS)],
        is_bigendian=False,
        point_step=step,
        row_step=step * n,
        data=array.array("B", packed.tobytes()),
        is_dense=True,
    )


def _byte_buffer(data) -> np.ndarray:
    try:
        return np.frombuffer(data, dtype=np.uint8)
    except TypeError:  # a plain list of ints
        return np.asarray(data, dtype=np.uint8)


def obstacles_from_cloud(msg: PointCloud2) -> np.ndarray:
    """(M, 7) float64 obstacles from a cloud with (at least) the obstacle fields.

    Fields may be FLOAT32 or FLOAT64, in any order, mixed with extra fields,
    either endianness, and rows may be padded (row_step > width*point_step).
    A cloud of width x height = 0 points is "no obstacles", whatever its fields
    (a default ``PointCloud2()`` included).
    """
    if int(msg.width) * int(msg.height) == 0:
        return np.zeros((0, len(OBSTACLE_FIELDS)))
    by_name = {}
    repeated = set()
    for f in msg.fields:
        if f.name in by_name:
            repeated.add(f.name)
        by_name[f.name] = f
    missing = [n for n in OBSTACLE_FIELDS if n not in by_name]
    if missing:
        raise MessageError("bad_cloud", f"PointCloud2 lacks fields {_listing(missing)} "
                                        f"(has {_listing(by_name)})")
    repeated = [n for n in OBSTACLE_FIELDS if n in repeated]
    if repeated:
        raise MessageError("bad_cloud", f"PointCloud2 repeats fields {_listing(repeated)}")
    endian = ">" if msg.is_bigendian else "<"
    point_step, row_step = int(msg.point_step), int(msg.row_step)
    formats, offsets = [], []
    for name in OBSTACLE_FIELDS:
        f = by_name[name]
        code = _FIELD_DTYPES.get(f.datatype)
        if code is None:
            raise MessageError("bad_cloud", f"field {name!r} has datatype {f.datatype}, "
                                            "expected FLOAT32 (7) or FLOAT64 (8)")
        if f.count not in (0, 1):
            raise MessageError("bad_cloud", f"field {name!r} has count {f.count}, expected 1")
        if f.offset + int(code[1]) > point_step:
            raise MessageError("bad_cloud", f"field {name!r} (offset {f.offset}) does not fit "
                                            f"in point_step {point_step}")
        formats.append(endian + code)
        offsets.append(int(f.offset))
    width, height = int(msg.width), int(msg.height)
    if row_step < width * point_step:
        raise MessageError("bad_cloud", f"row_step {row_step} < width {width} x point_step "
                                        f"{point_step}")
    buf = _byte_buffer(msg.data)
    needed = row_step * (height - 1) + width * point_step
    if buf.size < needed:
        raise MessageError("bad_cloud", f"PointCloud2 data has {buf.size} bytes, "
                                        f"{width}x{height} points need {needed}")
    dtype = np.dtype({"names": list(OBSTACLE_FIELDS), "formats": formats,
                      "offsets": offsets, "itemsize": point_step})
    if row_step == width * point_step:
        points = np.frombuffer(buf, dtype=dtype, count=width * height)
    else:
        points = np.concatenate([np.frombuffer(buf, dtype=dtype, count=width,
                                               offset=r * row_step) for r in range(height)])
    obs = np.stack([points[n].astype(np.float64) for n in OBSTACLE_FIELDS], axis=1)
    _check_finite(obs, OBSTACLE_FIELDS, "PointCloud2")
    return obs


# -------------------------------------------------------------------- diagnostics

def _stringify(value) -> str:
    if isinstance(value, str):
        return value
    if isinstance(value, (bool, np.bool_)):
        return str(bool(value))
    if isinstance(value, float):  # includes np.float64
        return repr(float(value))
    if isinstance(value, np.floating):  # float32/16: shortest repr at their precision
        return str(value)
    if isinstance(value, (int, np.integer)):
        return str(int(value))
    if isinstance(value, np.ndarray):
        return ",".join(_stringify(v) for v in value.ravel())
    if isinstance(value, (list, tuple)):
        return ",".join(_stringify(v) for v in value)
    return str(value)


def diagnostic_status(name: str, hardware_id: str, level, message: str,
                      values: Optional[Mapping] = None) -> DiagnosticStatus:
    """DiagnosticStatus with ``values`` stringified into KeyValue pairs.

    ``level`` is an int 0..3 or a DiagnosticStatus constant (OK, WARN, ERROR,
    STALE).  Floats keep full (repr) precision; lists/arrays are joined by ','.
    """
    if isinstance(level, (bytes, bytearray)):
        level = bytes(level)
    elif isinstance(level, (int, np.integer)) and not isinstance(level, bool):
        level = bytes([int(level)]) if 0 <= int(level) <= 255 else None
    else:
        level = None
    if level is None or len(level) != 1 or level[0] > 3:
        raise ValueError("level must be 0..3 (OK, WARN, ERROR, STALE)")
    return DiagnosticStatus(
        level=level, name=str(name), message=str(message), hardware_id=str(hardware_id),
        values=[KeyValue(key=str(k), value=_stringify(v)) for k, v in (values or {}).items()])


# ------------------------------------------------------------------ visualisation

def _points_array(positions, what: str, ndim: int) -> np.ndarray:
    pts = np.asarray(positions, dtype=np.float64)
    if pts.ndim != ndim or pts.shape[-1] not in (2, 3):
        raise MessageError("bad_size", f"{what} must have {ndim} dims ending in 2 or 3, "
                                       f"got shape {pts.shape}")
    if pts.shape[-1] == 2:
        pts = np.concatenate([pts, np.zeros(pts.shape[:-1] + (1,))], axis=-1)
    return pts


def path_from_positions(positions, frame_id: str, stamp) -> Path:
    """nav_msgs/Path through (N, 2|3) positions, identity orientations; each pose has its own
    copy of the path's header (editing one pose's header leaves the others alone)."""
    pts = _points_array(positions, "positions", 2)
    _check_finite(pts, ["x", "y", "z"], "path")
    header = make_header(frame_id, stamp)
    path = Path(header=header)
    poses = []
    for x, y, z in pts.tolist():
        pose = PoseStamped(header=Header(frame_id=header.frame_id, stamp=Time(sec=header.stamp.sec,
                                                                                nanosec=header.stamp.nanosec)))
        pose.pose.position = Point(x=x, y=y, z=z)
        pose.pose.orientation.w = 1.0
        poses.append(pose)
    path.poses = poses
    return path


def rollout_markers(rollouts, selected: Optional[int], names: Optional[Sequence[str]],
                    frame_id: str, stamp, ns: str = "rollouts") -> MarkerArray:
    """One LINE_STRIP per policy rollout (P, N, 2|3); marker id = policy index.

    The ``selected`` policy is drawn wide and green, the others thin and grey
    (``selected=None``: all grey).  ``names`` (optional) go into each marker's
    ``text`` for inspection; no DELETEALL is emitted, so ids stay stable.
    """
    pts = _points_array(rollouts, "rollouts", 3)
    count = pts.shape[0]
    if names is not None and len(names) != count:
        raise MessageError("bad_size", f"{len(names)} names for {count} rollouts")
    if selected is not None and not 0 <= int(selected) < count:
        raise ValueError(f"selected={selected} outside 0..{count - 1}")
    labels = list(names) if names is not None else [f"policy {i}" for i in range(count)]
    bad = [labels[i] for i in range(count) if not np.isfinite(pts[i]).all()]
    if bad:
        raise MessageError("non_finite", f"rollouts have non-finite points in {_listing(bad)}")
    header = make_header(frame_id, stamp)
    markers = []
    for i in range(count):
        chosen = selected is not None and i == int(selected)
        marker = Marker(header=header, ns=ns, id=i, type=Marker.LINE_STRIP, action=Marker.ADD)
        marker.pose.orientation.w = 1.0
        marker.scale.x = SELECTED_WIDTH if chosen else OTHER_WIDTH
        r, g, b, a = SELECTED_COLOR if chosen else OTHER_COLOR
        marker.color = ColorRGBA(r=r, g=g, b=b, a=a)
        marker.points = [Point(x=x, y=y, z=z) for x, y, z in pts[i].tolist()]
        if names is not None:
            marker.text = str(names[i])
        markers.append(marker)
    return MarkerArray(markers=markers)


SENSING_COLOR = (0.25, 0.5, 1.0, 0.5)       # exact in float32


def sensing_disk_marker(center, radius: float, frame_id: str, stamp, ns: str = "sensing",
                        segments: int = 64) -> Marker:
    """A closed LINE_STRIP circle of ``radius`` around ``center`` (2 or 3 values; the circle lies in
    the horizontal plane at the centre's z): the sensing range drawn beside the rollouts (id 0)."""
    c = _points_array(np.asarray(center, dtype=np.float64)[None], "center", 2)[0]
    if not (np.all(np.isfinite(c)) and np.isfinite(radius) and radius > 0):
        raise MessageError("non_finite", f"sensing disk needs a finite centre and radius > 0, got {c}, {radius}")
    a = np.linspace(0.0, 2.0 * np.pi, segments + 1)
    marker = Marker(header=make_header(frame_id, stamp), ns=ns, id=0, type=Marker.LINE_STRIP, action=Marker.ADD)
    marker.pose.orientation.w = 1.0
    marker.scale.x = OTHER_WIDTH
    marker.color = ColorRGBA(r=SENSING_COLOR[0], g=SENSING_COLOR[1], b=SENSING_COLOR[2], a=SENSING_COLOR[3])
    marker.points = [Point(x=x, y=y, z=float(c[2])) for x, y in zip((c[0] + radius * np.cos(a)).tolist(),
                                                                   (c[1] + radius * np.sin(a)).tolist())]
    marker.text = f"sensing range {radius:g} m"
    return marker
