"""Fuzz a live safety_filter node over ROS: every command it publishes must stay safe.

    .venv/bin/python test/stress/fuzz_node.py --messages 100000 [--scenario double_integrator|highway|quadrotor]
                                              [--seed S] [--node-param key:=value ...] [--out DIR]

As tests: ``pytest -m stress test/stress/test_fuzz_node.py`` (100000 messages per scenario); a
300-message run of the double integrator is part of the default suite.

The node runs as its own process with the scenario's parameters file (``plcbf_ros.launch.cli``:
``filter_args``, ``isolated_env``, the launcher's node start / stop; its own DDS domain on localhost). This
process drives its inputs with well-typed but hostile messages: NaN / Inf, huge and tiny values, wrong sizes and names,
malformed clouds (short data, small point_step or row_step, missing / repeated fields, wrong datatypes or
counts, huge widths), empty messages, odd stamps (future, past, zero, negative, out of order), floods of
nominal commands far faster than the node answers, all mixed into valid traffic (a random state near
the scenario's start, obstacles around it, in-box nominals, plans and paths) so the node also filters
real commands.

The message sequence is a pure function of ``--seed`` (``MessageFuzzer``; stamps are offsets from the
clock it is given); which messages the node takes depends on timing (its inputs keep only their newest
messages). Messages go out in bursts, one control "frame" at a time (state, obstacles, friction, plan,
path in random order, then one nominal or a flood), and after a burst with a nominal the driver waits
(at most ``--answer-wait`` s) for an answer: no sleep per message.

Every ``cmd`` is checked (``CommandChecker``): finite, m values with the ``inputs`` layout, inside the
model's input box (from the parameters file, ``launch._input_box``); so is the ``cmd`` that each
/diagnostics reports, and the diagnostics must keep coming (a gap longer than ``--hang`` s is a hang).
After the fuzz, clean frames must bring the node back to status ok (it recovers by itself). Printed:
messages sent per kind, commands checked, bad commands, node exits, status codes with counts, the node's
RSS before and after (/proc/PID/status VmRSS), durations. Exit status 1 on a bad command, a dead or hung
node, no answer at all, or no recovery; the report also goes to DIR/report.json.
"""
from __future__ import annotations

import argparse
import collections
import json
import os
import time
from pathlib import Path

import numpy as np


REPO = Path(__file__).resolve().parents[2]
TOPICS = ("state", "obstacles", "friction", "plan", "path", "nominal")
ROS_TOPICS = {"state": "/state", "obstacles": "/obstacles", "friction": "/friction", "plan": "/nominal_plan",
              "path": "/nominal_path", "nominal": "/nominal_cmd"}
BOX_TOL = 1e-9        # relative slack of the input-box check (the filter clips exactly)


# ----------------------------------------------------------------------------------- the target model

class Target:
    """What the fuzzer needs to know about the filtered model, read from the scenario's parameters file."""

    def __init__(self, scenario: str, params=None):
        from plcbf_ros.config import load_yaml, node_parameters, resolve_path
        from plcbf_ros.launch.cli import _input_box
        from plcbf_ros.models import make_model
        from plcbf_ros.scenarios import get_scenario

        sc = get_scenario(scenario)
        self.scenario = scenario
        self.params = resolve_path(params or sc.filter_config, key="--params")
        block = node_parameters(load_yaml(self.params), "safety_filter", str(self.params))
        model = make_model(block["model"], **(block.get("model_params") or {}))
        box = _input_box(self.params)
        if box is None:
            raise ValueError(f"cannot read the input box of {self.params}")
        self.input_names, self.u_min, self.u_max = box
        self.state_names = list(model.state_names)
        self.n, self.m = len(self.state_names), len(self.input_names)
        self.position_indices = list(model.position_indices)
        self.velocity_indices = list(model.velocity_indices)
        self.max_obstacles = int(block.get("max_obstacles", 8))
        self.x0 = np.asarray(sc.world(0).x0, float)


# ------------------------------------------------------------------------------- message generation

# Per topic: kinds the node's input checks must accept although they are odd ("edge": finite values far
# outside the box, odd stamps, other layouts) and kinds they must reject ("invalid": the conversion refuses
# them or runtime.Plausibility does; test/stress/test_fuzz_node.py checks every label against both).
EDGE_KINDS = {
    "state": ("shuffled_names", "tiny", "extra_arrays", "stamp_future", "stamp_past", "stamp_zero",
              "stamp_negative", "stamp_max", "stamp_out_of_order"),
    "obstacles": ("float64", "big_endian", "padded", "two_rows", "many", "empty", "default", "zero_height",
                  "stamp_odd"),
    "friction": ("tiny_valid", "edge_max"),
    "plan": ("outside_box", "huge", "one_row", "long"),
    "path": ("empty", "single", "long", "huge", "stamp_odd"),
    "nominal": ("outside_box", "huge", "tiny", "no_layout"),
}
INVALID_KINDS = {
    "state": ("nan", "inf", "neg_inf", "huge_position", "huge_speed", "missing_name", "unknown_name",
              "duplicate_name", "extra_name", "size_mismatch", "empty", "long_name", "all_nan"),
    "obstacles": ("nan", "inf", "huge_radius", "negative_radius", "zero_radius", "far_position", "fast",
                  "point_step_small", "row_step_small", "data_short", "data_empty", "missing_field",
                  "repeated_field", "wrong_datatype", "count_two", "huge_offset", "huge_width"),
    "friction": ("nan", "inf", "zero", "negative", "huge", "tiny", "too_high", "default"),
    "plan": ("nan", "wrong_labels", "wrong_strides", "wrong_columns", "zero_steps", "data_short",
             "empty", "one_dim"),
    "path": ("nan", "inf", "foreign_frame"),
    "nominal": ("nan", "inf", "short", "long", "empty", "huge_size", "two_dims", "dim_size",
                "data_offset"),
}
# Per frame: the chance that each input is sent, and of an edge / invalid kind when it is.
SEND_P = {"state": 0.95, "obstacles": 0.8, "friction": 0.4, "plan": 0.25, "path": 0.25}
EDGE_P, INVALID_P = 0.15, 0.25
FLOOD_P = 0.02                 # a frame whose nominal part is a flood
FLOOD_SIZE = (20, 200)         # valid nominals sent back to back
NOMINAL_FIRST_P = 0.1          # the nominal before the frame's perception messages


def is_invalid(kind: str) -> bool:
    """Whether a kind label 'topic.kind' names a message the node must reject."""
    topic, name = kind.split(".", 1)
    return name in INVALID_KINDS.get(topic, ())


class MessageFuzzer:
    """A deterministic stream of bursts of (kind, topic, message) for ``target``, from ``seed``.

    ``now_ns()`` gives the stamp base (nanoseconds): stamps are it plus offsets drawn from the seed, so with
    a fixed clock the stream (every field of every message) is a pure function of the seed.
    """

    def __init__(self, target: Target, seed: int, now_ns=time.time_ns):
        self.t, self.rng, self.now_ns = target, np.random.default_rng(seed), now_ns
        self.flood_count = 0

    # --- the stream
    def bursts(self):
        """Infinite: one list of (kind, topic, msg) per frame."""
        while True:
            yield self.frame()

    def frame(self) -> list:
        rng = self.rng
        perception = [self.message(topic) for topic in ("state", "obstacles", "friction", "plan", "path")
                      if rng.random() < SEND_P[topic]]
        order = rng.permutation(len(perception))
        perception = [perception[i] for i in order]
        if rng.random() < FLOOD_P:
            self.flood_count += 1
            nominal = [("nominal.flood", "nominal", self._nominal("valid"))
                       for _ in range(int(rng.integers(*FLOOD_SIZE)))]
        else:
            nominal = [self.message("nominal")]
        return nominal + perception if rng.random() < NOMINAL_FIRST_P else perception + nominal

    def message(self, topic: str):
        r = self.rng.random()
        pool = INVALID_KINDS[topic] if r < INVALID_P else EDGE_KINDS[topic] if r < INVALID_P + EDGE_P else None
        kind = "valid" if pool is None else str(pool[int(self.rng.integers(len(pool)))])
        return f"{topic}.{kind}", topic, getattr(self, "_" + topic)(kind)

    # --- helpers
    def _stamp(self, offset_s: float = 0.0):
        from builtin_interfaces.msg import Time

        ns = max(0, self.now_ns() + int(offset_s * 1e9))
        sec, nsec = divmod(ns, 1_000_000_000)
        return Time(sec=min(sec, 2**31 - 1), nanosec=nsec)

    def _odd_stamp(self):
        from builtin_interfaces.msg import Time

        choice = int(self.rng.integers(4))
        if choice == 0:
            return Time(sec=2**31 - 1, nanosec=999_999_999)
        if choice == 1:
            return Time(sec=-int(self.rng.integers(1, 2**31)), nanosec=int(self.rng.integers(10**9)))
        if choice == 2:
            return Time()
        return self._stamp(float(self.rng.uniform(-5.0, 5.0)))

    def _valid_state(self) -> np.ndarray:
        x = self.t.x0 + self.rng.uniform(-0.2, 0.2, self.t.n)
        x[self.t.position_indices] += self.rng.uniform(-3.0, 3.0, len(self.t.position_indices))
        return x

    def _position(self) -> np.ndarray:
        return self.t.x0[self.t.position_indices]

    # --- state (sensor_msgs/JointState)
    def _state(self, kind: str):
        from sensor_msgs.msg import JointState

        rng, names = self.rng, list(self.t.state_names)
        x = self._valid_state()
        stamp = self._stamp()
        j = int(rng.integers(self.t.n))
        if kind in ("nan", "inf", "neg_inf"):
            x[j] = {"nan": np.nan, "inf": np.inf, "neg_inf": -np.inf}[kind]
        elif kind == "all_nan":
            x[:] = np.nan
        elif kind == "huge_position":
            x[self.t.position_indices[0]] = float(rng.choice([1e300, -1e300, 1e5, np.finfo(float).max]))
        elif kind == "huge_speed":
            x[self.t.velocity_indices] = 1e3 if rng.random() < 0.5 else 1e200
        elif kind == "tiny":
            x = x * 1e-300 if rng.random() < 0.5 else np.full(self.t.n, 5e-324)
        elif kind == "missing_name":
            del names[j]
            x = np.delete(x, j)
        elif kind == "unknown_name":
            names[j] = names[j] + "_typo"
        elif kind == "duplicate_name":
            names[(j + 1) % self.t.n] = names[j]
        elif kind == "extra_name":
            names.append("wheel_joint")
            x = np.append(x, 0.0)
        elif kind == "long_name":
            names[j] = "q" * 4096
        elif kind.startswith("stamp_"):
            stamp = self._state_stamp(kind)
        msg = JointState(name=names, position=x.tolist())
        msg.header.stamp = stamp
        if kind == "shuffled_names":
            order = rng.permutation(self.t.n)
            msg.name, msg.position = [names[i] for i in order], [float(x[i]) for i in order]
        elif kind == "size_mismatch":
            msg.position = x[: -1].tolist() if rng.random() < 0.5 else x.tolist() + [1.0]
        elif kind == "empty":
            msg = JointState()
        elif kind == "extra_arrays":
            msg.velocity = rng.normal(size=int(rng.integers(0, 9))).tolist()
            msg.effort = [np.nan] * int(rng.integers(0, 3))
        return msg

    def _state_stamp(self, kind: str):
        from builtin_interfaces.msg import Time

        if kind == "stamp_negative":
            return Time(sec=-int(self.rng.integers(1, 2**31)), nanosec=int(self.rng.integers(10**9)))
        if kind == "stamp_max":
            return Time(sec=2**31 - 1, nanosec=999_999_999)
        if kind == "stamp_zero":
            return Time()
        offset = {"stamp_future": 1e6, "stamp_past": -1e6}.get(kind)
        return self._stamp(offset if offset is not None else -float(self.rng.uniform(0.05, 2.0)))

    # --- obstacles (sensor_msgs/PointCloud2)
    def _valid_obstacles(self, k=None) -> np.ndarray:
        rng = self.rng
        k = int(rng.integers(0, self.t.max_obstacles + 3)) if k is None else k
        obs = np.zeros((k, 7))
        obs[:, 0:2] = self._position()[:2] + rng.uniform(-8.0, 8.0, (k, 2))
        obs[:, 3:5] = rng.normal(0.0, 0.5, (k, 2))
        obs[:, 6] = rng.uniform(0.3, 1.5, k)
        return obs

    def _obstacles(self, kind: str):
        from sensor_msgs.msg import PointCloud2, PointField

        from plcbf_ros.ros.conversions import OBSTACLE_FIELDS, obstacles_to_cloud

        rng = self.rng
        if kind == "default":
            return PointCloud2()
        if kind == "empty":
            return obstacles_to_cloud(np.zeros((0, 7)), "map", self._stamp())
        obs = self._valid_obstacles(int(rng.integers(self.t.max_obstacles + 5, 200)) if kind == "many" else
                                    max(1, int(rng.integers(0, self.t.max_obstacles + 3))) if kind != "valid" else None)
        j = int(rng.integers(len(obs))) if len(obs) else 0
        values = {"nan": np.nan, "inf": np.inf}
        col = int(rng.integers(7))
        if kind in values:
            obs[j, col] = values[kind] * (1 if rng.random() < 0.5 else -1)
        elif kind == "huge_radius":
            obs[j, 6] = float(rng.choice([1e3, 1e30, 3e38]))
        elif kind == "negative_radius":
            obs[j, 6] = -float(rng.uniform(0.1, 5.0))
        elif kind == "zero_radius":
            obs[j, 6] = 0.0
        elif kind == "far_position":
            obs[j, 0] = 1e5 if rng.random() < 0.5 else -3e38
        elif kind == "fast":
            obs[j, 3] = 1e4
        dtype = "<f8" if kind == "float64" else ">f4" if kind == "big_endian" else "<f4"
        size = 8 if kind == "float64" else 4
        pad = 8 if kind == "padded" else 0
        step = 7 * size + pad
        with np.errstate(over="ignore", invalid="ignore"):
            table = obs.astype(dtype)
        rows = np.zeros((len(obs), step), np.uint8)
        rows[:, : 7 * size] = table.view(np.uint8).reshape(len(obs), 7 * size)
        datatype = PointField.FLOAT64 if kind == "float64" else PointField.FLOAT32
        fields = [PointField(name=n, offset=size * i, datatype=datatype, count=1)
                  for i, n in enumerate(OBSTACLE_FIELDS)]
        width, height, row_step, data = len(obs), 1, step * len(obs), rows.tobytes()
        if kind == "padded":                        # rows padded too
            row_step, data = row_step + 16, data + b"\0" * 16
        elif kind == "two_rows" and len(obs) >= 2:
            half = len(obs) // 2
            width, height, row_step, data = half, 2, step * half, rows[: 2 * half].tobytes()
        elif kind == "zero_height":
            height = 0
        elif kind == "point_step_small":
            step = int(rng.integers(1, 7 * size))
        elif kind == "row_step_small":
            row_step = max(0, step * width - int(rng.integers(1, step + 1)))
        elif kind == "data_short":
            data = data[: max(0, len(data) - int(rng.integers(1, step + 1)))]
        elif kind == "data_empty":
            data = b""
        elif kind == "missing_field":
            del fields[int(rng.integers(7))]
        elif kind == "repeated_field":
            fields.append(PointField(name=fields[int(rng.integers(7))].name, offset=0, datatype=datatype, count=1))
        elif kind == "wrong_datatype":
            fields[int(rng.integers(7))].datatype = int(rng.choice([0, 1, 2, 3, 4, 5, 6, 9, 255]))
        elif kind == "count_two":
            fields[int(rng.integers(7))].count = int(rng.choice([2, 7, 2**32 - 1]))
        elif kind == "huge_offset":
            fields[int(rng.integers(7))].offset = 2**32 - 4
        elif kind == "huge_width":
            width, row_step = 2**32 - 1, 2**32 - 1
        header_stamp = self._odd_stamp() if kind == "stamp_odd" else self._stamp()
        msg = PointCloud2(height=height, width=width, fields=fields, is_bigendian=kind == "big_endian",
                          point_step=step, row_step=row_step, data=data, is_dense=True)
        msg.header.frame_id, msg.header.stamp = "map", header_stamp
        return msg

    # --- friction (std_msgs/Float64)
    def _friction(self, kind: str):
        from std_msgs.msg import Float64

        values = {"valid": float(self.rng.uniform(0.2, 1.0)), "tiny_valid": 0.01, "edge_max": 3.0,
                  "nan": np.nan, "inf": float(self.rng.choice([np.inf, -np.inf])), "zero": 0.0,
                  "negative": -float(self.rng.uniform(0.01, 10.0)), "huge": 1e300, "tiny": 1e-300,
                  "too_high": float(self.rng.uniform(3.5, 100.0)), "default": 0.0}
        return Float64() if kind == "default" else Float64(data=values[kind])

    # --- nominal command (std_msgs/Float64MultiArray)
    def _in_box(self, *shape) -> np.ndarray:
        return self.rng.uniform(self.t.u_min, self.t.u_max, shape + (self.t.m,))

    def _nominal(self, kind: str):
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        from plcbf_ros.ros.conversions import command_to_msg

        rng, m = self.rng, self.t.m
        u = self._in_box()
        j = int(rng.integers(m))
        if kind in ("nan", "inf"):
            u[j] = np.nan if kind == "nan" else float(rng.choice([np.inf, -np.inf]))
        elif kind == "huge":
            u[j] = float(rng.choice([1e300, -1e300, np.finfo(float).max]))
        elif kind == "tiny":
            u[:] = float(rng.choice([5e-324, -5e-324, 1e-300]))
        elif kind == "outside_box":
            u = u * float(rng.uniform(1.5, 10.0)) + np.sign(u) * np.abs(self.t.u_max - self.t.u_min)
        if kind in ("nan", "inf"):
            msg = Float64MultiArray(data=u.tolist())
            msg.layout.dim = [MultiArrayDimension(label="inputs", size=m, stride=m)]
            return msg
        msg = command_to_msg(u)
        if kind == "short":
            msg.data = u[:-1].tolist()
        elif kind == "long":
            msg.data = u.tolist() + [0.0]
        elif kind == "empty":
            msg = Float64MultiArray()
        elif kind == "huge_size":
            msg = Float64MultiArray(data=rng.normal(size=int(rng.integers(1000, 5000))).tolist())
        elif kind == "no_layout":
            msg = Float64MultiArray(data=u.tolist())
        elif kind == "two_dims":
            msg.layout.dim = [MultiArrayDimension(label="steps", size=1, stride=m),
                              MultiArrayDimension(label="inputs", size=m, stride=m)]
        elif kind == "dim_size":
            msg.layout.dim[0].size = m + 1 + int(rng.integers(100))
        elif kind == "data_offset":
            msg.layout.data_offset = int(rng.integers(1, 2**32))
        return msg

    # --- nominal plan (std_msgs/Float64MultiArray, ('steps', 'inputs'))
    def _plan(self, kind: str):
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        from plcbf_ros.ros.conversions import plan_to_msg

        rng, m = self.rng, self.t.m
        k = 1 if kind == "one_row" else int(rng.integers(200, 400)) if kind == "long" else int(rng.integers(2, 40))
        plan = self._in_box(k)
        if kind == "outside_box":
            plan *= 5.0
        elif kind == "nan":
            plan[int(rng.integers(k)), int(rng.integers(m))] = np.nan
        elif kind == "huge":
            plan[int(rng.integers(k)):, int(rng.integers(m))] = float(rng.choice([1e300, -1e300, 1e15]))
            return self._raw_plan(plan)
        if kind == "nan":
            return self._raw_plan(plan)
        msg = plan_to_msg(plan)
        if kind == "wrong_labels":
            msg.layout.dim[0].label = "rows"
        elif kind == "wrong_strides":
            msg.layout.dim[0].stride += 1
        elif kind == "wrong_columns":
            msg.layout.dim[1].size = m + 1
            msg.layout.dim[1].stride = m + 1
        elif kind == "zero_steps":
            msg.layout.dim[0].size, msg.layout.dim[0].stride, msg.data = 0, 0, []
        elif kind == "data_short":
            msg.data = plan.ravel()[:-1].tolist()
        elif kind == "empty":
            msg = Float64MultiArray()
        elif kind == "one_dim":
            msg.layout.dim = [MultiArrayDimension(label="inputs", size=k * m, stride=k * m)]
        return msg

    @staticmethod
    def _raw_plan(plan):
        """A well-laid-out plan message whose values plan_to_msg would refuse (non-finite)."""
        from std_msgs.msg import Float64MultiArray, MultiArrayDimension

        k, m = plan.shape
        msg = Float64MultiArray(data=plan.ravel().tolist())
        msg.layout.dim = [MultiArrayDimension(label="steps", size=k, stride=k * m),
                          MultiArrayDimension(label="inputs", size=m, stride=m)]
        return msg

    # --- nominal path (nav_msgs/Path)
    def _path(self, kind: str):
        from geometry_msgs.msg import PoseStamped
        from nav_msgs.msg import Path as PathMsg

        rng = self.rng
        if kind == "empty":
            return PathMsg()
        w = 1 if kind == "single" else int(rng.integers(500, 2000)) if kind == "long" else int(rng.integers(2, 20))
        pts = np.zeros((w, 3))
        pts[:, :2] = self._position()[:2] + np.cumsum(rng.uniform(-1.0, 2.0, (w, 2)), axis=0)
        i = int(rng.integers(w))
        if kind == "nan":
            pts[i, int(rng.integers(2))] = np.nan
        elif kind == "inf":
            pts[i, int(rng.integers(2))] = float(rng.choice([np.inf, -np.inf]))
        elif kind == "huge":
            pts[i:, int(rng.integers(2))] = float(rng.choice([1e300, -1e300, 1e12]))
        msg = PathMsg()
        msg.header.frame_id = "map"
        msg.header.stamp = self._odd_stamp() if kind == "stamp_odd" else self._stamp()
        poses = []
        for p in pts.tolist():
            pose = PoseStamped()
            pose.pose.position.x, pose.pose.position.y, pose.pose.position.z = p
            pose.pose.orientation.w = 1.0
            poses.append(pose)
        if kind == "foreign_frame":
            poses[i].header.frame_id = "odom"
        msg.poses = poses
        return msg


# --------------------------------------------------------------------------------------- the checks

def command_problem(values, layout_dims, lo, hi):
    """None, or why a published command (its data and layout dims) is not safe to apply."""
    u = np.asarray(values, dtype=float).reshape(-1)
    if u.shape != lo.shape:
        return f"{u.size} values, expected {lo.size}"
    if not np.all(np.isfinite(u)):
        return f"non-finite values {u.tolist()}"
    slack = BOX_TOL * np.maximum(1.0, np.abs(hi - lo))
    if np.any(u < lo - slack) or np.any(u > hi + slack):
        return f"{u.tolist()} outside the input box [{lo.tolist()}, {hi.tolist()}]"
    if layout_dims is not None and (len(layout_dims) != 1 or layout_dims[0].size != lo.size
                                    or layout_dims[0].label != "inputs"):
        return f"layout {[(d.label, d.size) for d in layout_dims]} is not one 'inputs' dim of size {lo.size}"
    return None


def _parse_list(text: str):
    try:
        return [float(v) for v in text.split(",")] if text else []
    except ValueError:
        return None


class CommandChecker:
    """Checks every /cmd and /diagnostics message and keeps the counts the report prints."""

    KEEP = 10         # bad commands kept with their details

    def __init__(self, u_min, u_max, clock=time.monotonic):
        self.lo, self.hi = np.asarray(u_min, float), np.asarray(u_max, float)
        self.clock = clock
        self.commands = self.diag_commands = self.bad = self.diagnostics = 0
        self.bad_examples = []
        self.status_counts = collections.Counter()        # of the diagnostics that carry a command
        self.timer_status_counts = collections.Counter()  # of the status-only diagnostics
        self.load = {}        # the node's last nominal_received / nominal_dropped (its overload counters), if any
        self.last_diag = None
        self.max_diag_gap = 0.0
        self.context = ""       # what was sent last (set by the driver; kept with a bad command)

    def _flag(self, where: str, why: str, values):
        self.bad += 1
        if len(self.bad_examples) < self.KEEP:
            self.bad_examples.append({"where": where, "why": why, "values": values, "after": self.context})

    def on_cmd(self, msg) -> None:
        self.commands += 1
        why = command_problem(list(msg.data), list(msg.layout.dim), self.lo, self.hi)
        if why is not None:
            self._flag("cmd", why, list(msg.data))

    def on_diagnostics(self, msg) -> None:
        now = self.clock()
        if self.last_diag is not None:
            self.max_diag_gap = max(self.max_diag_gap, now - self.last_diag)
        self.last_diag = now
        self.diagnostics += 1
        for st in msg.status:
            if "safety_filter" not in st.name:
                continue
            values = {kv.key: kv.value for kv in st.values if kv.value != "n/a"}
            code = values.get("status_code")
            label = f"{code} {values.get('reason', '?')}"
            for key in ("nominal_received", "nominal_dropped"):
                if key in values:
                    self.load[key] = values[key]
            if "cmd" not in values:
                self.timer_status_counts[label] += 1
                continue
            self.diag_commands += 1
            self.status_counts[label] += 1
            u = _parse_list(values["cmd"])
            why = "unparsable cmd" if u is None else command_problem(u, None, self.lo, self.hi)
            if why is not None:
                self._flag("diagnostics", why, values["cmd"])

    def codes_seen(self) -> set:
        return {int(label.split()[0]) for label in self.status_counts | self.timer_status_counts
                if label.split()[0].lstrip("-").isdigit()}


# ----------------------------------------------------------------------------------------- the run

def rss_kb(pid: int):
    """VmRSS of process ``pid`` [kB], None once it is gone."""
    try:
        for line in Path(f"/proc/{pid}/status").read_text().splitlines():
            if line.startswith("VmRSS:"):
                return int(line.split()[1])
    except OSError:
        pass
    return None


def vm_description() -> str:
    model = "unknown CPU"
    try:
        for line in Path("/proc/cpuinfo").read_text().splitlines():
            if line.startswith("model name"):
                model = line.split(":", 1)[1].strip()
                break
    except OSError:
        pass
    return f"{os.cpu_count()}-core {model}, load {os.getloadavg()[0]:.1f}"


class Driver:
    """The bench's own ROS side: one publisher per input, /cmd and /diagnostics taken without an executor."""

    def __init__(self, context, checker: CommandChecker):
        import rclpy
        from diagnostic_msgs.msg import DiagnosticArray
        from nav_msgs.msg import Path as PathMsg
        from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
        from sensor_msgs.msg import JointState, PointCloud2
        from std_msgs.msg import Float64, Float64MultiArray

        self.node = rclpy.create_node("fuzz_driver", context=context, start_parameter_services=False,
                                      enable_rosout=False)
        types = {"state": JointState, "obstacles": PointCloud2, "friction": Float64, "plan": Float64MultiArray,
                 "path": PathMsg, "nominal": Float64MultiArray}
        self.pubs = {t: self.node.create_publisher(types[t], ROS_TOPICS[t], 10) for t in TOPICS}
        deep = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=10000, reliability=ReliabilityPolicy.RELIABLE)
        self.subs = [(self.node.create_subscription(Float64MultiArray, "/cmd", lambda _m: None, deep), checker.on_cmd),
                     (self.node.create_subscription(DiagnosticArray, "/diagnostics", lambda _m: None, deep),
                      checker.on_diagnostics)]

    def matched(self) -> bool:
        return all(p.get_subscription_count() > 0 for p in self.pubs.values()) and \
            self.node.count_publishers("/cmd") > 0

    def drain(self) -> int:
        """Take and check everything queued; returns how many messages that was."""
        taken = 0
        for sub, on in self.subs:
            while (got := sub.handle.take_message(sub.msg_type, sub.raw)) is not None:
                on(got[0])
                taken += 1
        return taken

    def destroy(self):
        self.node.destroy_node()


def _wait_until(cond, driver: Driver, proc, limit_s: float) -> bool:
    deadline = time.monotonic() + limit_s
    while not cond():
        if proc.poll() is not None or time.monotonic() > deadline:
            return False
        if not driver.drain():
            time.sleep(0.002)
    return True


def node_process_api():
    """(start, stop) of the launcher's node processes (plcbf_ros.launch.children)."""
    from plcbf_ros.launch.children import start_node, stop_nodes

    return start_node, stop_nodes


def run_fuzz(scenario: str = "double_integrator", messages: int = 100_000, seed: int = 0, *, out=None, params=None,
             domain_id=None, node_params=(), answer_wait_s: float = 0.03, hang_s: float = 20.0,
             startup_s: float = 180.0, recovery_s: float = 20.0, quiet: bool = False) -> dict:
    """Start the node, send ``messages`` fuzzed messages, check every answer; returns the report dict."""
    import rclpy

    from plcbf_ros.launch.cli import filter_args, isolated_env

    start_node, stop_nodes = node_process_api()
    target = Target(scenario, params)
    out = Path(out or REPO / "out" / f"fuzz-{scenario}-{time.strftime('%Y%m%d-%H%M%S')}")
    out.mkdir(parents=True, exist_ok=True)
    env = isolated_env(domain_id)
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    checker = CommandChecker(target.u_min, target.u_max)
    run = _Run(MessageFuzzer(target, seed), checker, messages, answer_wait_s, hang_s, quiet)
    report = {"scenario": scenario, "seed": seed, "messages_requested": messages, "params": str(target.params),
              "vm": vm_description(), "out": str(out), "failures": []}
    context = rclpy.Context()
    t_launch = time.monotonic()
    try:
        os.environ.update({k: env[k] for k in saved})
        rclpy.init(args=[], context=context, domain_id=int(env["ROS_DOMAIN_ID"]))   # not our argv
        driver = Driver(context, checker)
        args = filter_args(target.params) + [a for kv in node_params for a in ("-p", kv)]
        proc, log = start_node("safety_filter", args, env, out)
        try:
            if _wait_until(lambda: checker.diagnostics > 0 and driver.matched(), driver, proc, startup_s):
                report["startup_s"] = round(time.monotonic() - t_launch, 2)
                report["rss_kb_ready"] = rss_kb(proc.pid)
                run.loop(driver, proc, report)
                if run.died is None:
                    report["recovered"], report["recovery_s"] = _recover(target, driver, checker, proc, recovery_s)
                    _wait_until(lambda: False, driver, proc, 0.3)        # the last answers in flight
                report["rss_kb_end"] = rss_kb(proc.pid)
            else:
                run.died = "did not become ready" if proc.poll() is None else \
                    f"exited during start-up (code {proc.returncode})"
        finally:
            alive_at_end = proc.poll() is None
            codes = stop_nodes({"safety_filter": (proc, log)})
            driver.drain()
            driver.destroy()
    finally:
        rclpy.try_shutdown(context=context)
        for k, v in saved.items():
            if v is None:
                os.environ.pop(k, None)
            else:
                os.environ[k] = v
    report.update({
        "sent_per_kind": dict(sorted(run.sent.items())),
        "invalid_sent": sum(c for k, c in run.sent.items() if is_invalid(k)),
        "floods": run.fuzzer.flood_count,
        "commands_checked": checker.commands, "diagnostic_commands_checked": checker.diag_commands,
        "diagnostics": checker.diagnostics, "bad_commands": checker.bad, "bad_examples": checker.bad_examples,
        "status_counts": dict(checker.status_counts.most_common()),
        "timer_status_counts": dict(checker.timer_status_counts.most_common()),
        "codes_seen": sorted(checker.codes_seen()), "node_load": dict(checker.load),
        "max_diagnostics_gap_s": round(checker.max_diag_gap, 3),
        "node_exits": int(run.died is not None and not alive_at_end), "node_restarts": 0, "node_failure": run.died,
        "node_alive_at_end": alive_at_end and run.died is None, "stop_exit_code": codes.get("safety_filter"),
        "wall_s": round(time.monotonic() - t_launch, 2)})
    if run.died is not None:
        report["last_bursts"] = list(run.recent)
    report["failures"] = failures(report)
    (out / "report.json").write_text(json.dumps(report, indent=1, default=str))
    return report


class _Run:
    """The send loop: bursts out, answers in and checked, the node watched (exit, hang)."""

    def __init__(self, fuzzer: MessageFuzzer, checker: CommandChecker, messages: int, answer_wait_s: float,
                 hang_s: float, quiet: bool):
        self.fuzzer, self.checker, self.messages = fuzzer, checker, messages
        self.answer_wait_s, self.hang_s, self.quiet = answer_wait_s, hang_s, quiet
        self.sent = collections.Counter()
        self.recent = collections.deque(maxlen=20)          # the last bursts' kinds (for a reproduction)
        self.died = None

    def loop(self, driver: Driver, proc, report: dict) -> None:
        checker, messages = self.checker, self.messages
        total, t0, last_print = 0, time.monotonic(), time.monotonic()
        warm_at = min(messages, max(1000, messages // 20))
        for burst in self.fuzzer.bursts():
            burst = burst[: messages - total]
            for kind, topic, msg in burst:
                driver.pubs[topic].publish(msg)
                self.sent[kind] += 1
            before, total = total, total + len(burst)
            kinds = [k for k, _, _ in burst]
            self.recent.append((before, kinds))
            checker.context = f"messages {before}..{total - 1}: {kinds[:12]}"
            if before < warm_at <= total:
                report["rss_kb_warm"] = rss_kb(proc.pid)
            self._await_answer(driver, any(topic == "nominal" for _, topic, _ in burst))
            if proc.poll() is not None:
                self.died = f"exited with code {proc.returncode} after message {total - 1}"
                break
            if checker.last_diag is not None and time.monotonic() - checker.last_diag > self.hang_s:
                self.died = f"no /diagnostics for {self.hang_s:g} s after message {total - 1} (hang)"
                break
            if not self.quiet and time.monotonic() - last_print >= 5.0:
                last_print = time.monotonic()
                print(f"  {total}/{messages} sent, {checker.commands} commands checked, {checker.bad} bad, node RSS "
                      f"{(rss_kb(proc.pid) or 0) / 1024:.1f} MB, {time.monotonic() - t0:.0f} s", flush=True)
            if total >= messages:
                break
        report["fuzz_s"] = round(time.monotonic() - t0, 2)
        report["messages_sent"] = total

    def _await_answer(self, driver: Driver, has_nominal: bool) -> None:
        """Drain; after a burst with a nominal, until one more command arrived or answer_wait_s passed."""
        answers = self.checker.commands
        deadline = time.monotonic() + (self.answer_wait_s if has_nominal else 0.0)
        while True:
            got = driver.drain()
            if self.checker.commands > answers or time.monotonic() >= deadline:
                return
            if not got:
                time.sleep(0.0005)


def _recover(t: Target, driver: Driver, checker: CommandChecker, proc, limit_s: float):
    """Clean frames (the start state, no obstacles, mu = 1, a zero nominal) until an ok command answers."""
    from std_msgs.msg import Float64

    from plcbf_ros.ros.conversions import command_to_msg, joint_state_from_state, obstacles_to_cloud

    start, frames = time.monotonic(), 0
    ok0 = sum(c for label, c in checker.status_counts.items() if label.startswith("0 "))
    while time.monotonic() - start < limit_s and proc.poll() is None:
        driver.pubs["state"].publish(joint_state_from_state(t.x0, t.state_names, time.time_ns()))
        driver.pubs["obstacles"].publish(obstacles_to_cloud(np.zeros((0, 7)), "map", time.time_ns()))
        driver.pubs["friction"].publish(Float64(data=1.0))
        driver.pubs["nominal"].publish(command_to_msg(np.zeros(t.m)))
        frames += 1
        _wait_until(lambda: False, driver, proc, 0.05)
        ok = sum(c for label, c in checker.status_counts.items() if label.startswith("0 "))
        if frames >= 3 and ok > ok0:
            return True, round(time.monotonic() - start, 2)
    return False, round(time.monotonic() - start, 2)


def failures(report: dict) -> list:
    """Why the run failed (empty: it passed)."""
    out = []
    if report.get("bad_commands", 0):
        out.append(f"{report['bad_commands']} bad commands")
    if report.get("node_failure"):
        out.append(f"node {report['node_failure']}")
    if not report.get("commands_checked"):
        out.append("no command was answered")
    if report.get("node_failure") is None and not report.get("recovered", False):
        out.append("the node did not return to status ok on clean inputs")
    return out


def format_report(r: dict) -> str:
    def mb(kb):
        return "n/a" if kb is None else f"{kb / 1024:.1f} MB"

    by_topic = collections.defaultdict(list)
    for kind, c in r.get("sent_per_kind", {}).items():
        topic, name = kind.split(".", 1)
        by_topic[topic].append(f"{name} {c}")
    lines = [f"fuzz_node: {r['scenario']}, seed {r['seed']}, {r.get('messages_sent', 0)} messages "
             f"({r.get('invalid_sent', 0)} invalid, {r.get('floods', 0)} floods) on {r['vm']}"]
    for topic in TOPICS:
        if topic in by_topic:
            n = sum(int(s.rsplit(" ", 1)[1]) for s in by_topic[topic])
            lines.append(f"  sent {ROS_TOPICS[topic]} {n}: " + ", ".join(by_topic[topic]))
    load = r.get("node_load", {})
    answers = ""
    if {"nominal_received", "nominal_dropped"} <= set(load):
        answers = f"; the node answered {int(load['nominal_received']) - int(load['nominal_dropped'])} of " \
                  f"{load['nominal_received']} received, dropped {load['nominal_dropped']}"
    lines += [
        f"commands checked: {r['commands_checked']} on /cmd, {r['diagnostic_commands_checked']} in /diagnostics "
        f"(nominals sent: {sum(c for k, c in r.get('sent_per_kind', {}).items() if k.startswith('nominal.'))}"
        f"{answers})",
        f"bad commands: {r['bad_commands']}",
        f"node exits: {r['node_exits']}, restarts: {r['node_restarts']}"
        + (f" ({r['node_failure']})" if r.get("node_failure") else "")
        + f"; stopped by SIGINT with code {r['stop_exit_code']}",
        "status codes of commands: " + ", ".join(f"{k} x{v}" for k, v in r["status_counts"].items()),
        "status codes of status ticks: " + ", ".join(f"{k} x{v}" for k, v in r["timer_status_counts"].items()),
        f"diagnostics: {r['diagnostics']}, longest gap {r['max_diagnostics_gap_s']} s",
        f"node RSS: ready {mb(r.get('rss_kb_ready'))}, warm {mb(r.get('rss_kb_warm'))}, end {mb(r.get('rss_kb_end'))}",
        f"recovered to ok on clean inputs: {r.get('recovered')} ({r.get('recovery_s')} s)",
        f"duration: fuzz {r.get('fuzz_s')} s, start-up {r.get('startup_s')} s, total {r['wall_s']} s",
    ]
    for ex in r.get("bad_examples", []):
        lines.append(f"  BAD {ex['where']}: {ex['why']} (after {ex['after']})")
    if r.get("last_bursts"):
        lines.append(f"  last bursts before the failure: {r['last_bursts'][-3:]}")
    lines.append("FAIL: " + "; ".join(r["failures"]) if r["failures"] else "PASS")
    return "\n".join(lines)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--messages", type=int, default=100_000)
    ap.add_argument("--scenario", default="double_integrator", choices=("double_integrator", "highway", "quadrotor"))
    ap.add_argument("--seed", type=int, default=0)
    ap.add_argument("--params", default=None, help="parameters file (default: the scenario's)")
    ap.add_argument("--node-param", action="append", default=[], metavar="KEY:=VALUE",
                    help="extra -p for the node (repeatable), e.g. predict_state_to_now:=true")
    ap.add_argument("--domain-id", type=int, default=None, help="ROS_DOMAIN_ID (default: from the pid)")
    ap.add_argument("--answer-wait", type=float, default=0.03, help="s to wait for an answer after a nominal")
    ap.add_argument("--hang", type=float, default=20.0, help="s without /diagnostics that count as a hang")
    ap.add_argument("--out", default=None, help="folder for the node log and report.json")
    ap.add_argument("--quiet", action="store_true")
    args = ap.parse_args(argv)
    report = run_fuzz(args.scenario, args.messages, args.seed, out=args.out, params=args.params,
                      domain_id=args.domain_id, node_params=args.node_param, answer_wait_s=args.answer_wait,
                      hang_s=args.hang, quiet=args.quiet)
    print(format_report(report), flush=True)
    print(f"report: {Path(report['out']) / 'report.json'}, node log: {Path(report['out']) / 'safety_filter.log'}")
    return 1 if report["failures"] else 0


if __name__ == "__main__":
    raise SystemExit(main())
