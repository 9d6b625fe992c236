"""The replay's side of ``plcbf-replay --ros`` (replay_ros.py): its node, the spawned safety_filter.

Session is an rclpy node of its own context with a reliable publisher per played topic and /clock, and
subscriptions capturing /cmd and the safety filter's /diagnostics answers; wait_ready is the start-up
handshake, play the paced playback (lockstep or free-run); spawn starts the node the way plcbf-launch
starts its nodes, from a parameters file written by write_params_file.
"""
from __future__ import annotations

import contextlib
import importlib
import os
import re
import time
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..runtime import given
from .offline import TOPIC_TYPES, ReplayError

PREROLL_S = 1.0             # bag seconds of /clock before the first message (the node's clock starts there)
CLOCK_STEP_S = 0.1          # longest stretch of bag time without a /clock tick
SLIP_S = 0.01               # the replay this late (wall s) shifts its schedule instead of catching up
LOCKSTEP_GIVE_UP = 3        # consecutive nominals without an answer after which lockstep stops waiting
CLOCK_MATCH_S = 10.0        # wall s between a node subscribing to the inputs and to /clock (use_sim_time)


@dataclass
class Answer:
    """One answer of a node (recorded or live): a /diagnostics status that carries nominal and cmd."""
    t: float                 # log time [ns] (recorded) or receipt time [monotonic s] (live)
    nominal: tuple
    cmd: np.ndarray
    policy: Optional[str]
    status: int
    ok: bool                 # status ok and mode filter: what the offline replay compares too
    dropped_now: int = 0


def parse_answer(t, values: dict) -> Optional[Answer]:
    """The Answer in one DiagnosticStatus's {key: value}, or None (a status report, no nominal answered)."""
    if "nominal" not in values or "cmd" not in values:
        return None
    status = int(values.get("status_code", -1))
    return Answer(t, tuple(float(v) for v in values["nominal"].split(",")),
                   np.array([float(v) for v in values["cmd"].split(",")]), values.get("selected_policy"), status,
                   status == 0 and values.get("mode", "filter") == "filter", int(values.get("nominal_dropped_now", 0)))


_FLOAT = re.compile(r"^[-+]?(\d+\.?\d*|\.\d+)([eE][-+]?\d+)?$")


def ros_value(v):
    """A parameter value as a ROS parameters file gives it to the node: PyYAML (which read the recorded
    parameters) reads a plain ``1.0e9`` or ``1e-3`` as a string where rcl reads a double (a number PyYAML
    does read as one, kept as a string, was quoted: it stays a string), and a ROS list has one type."""
    import yaml

    if isinstance(v, dict):
        return {k: ros_value(x) for k, x in v.items()}
    if isinstance(v, str) and _FLOAT.match(v.strip()) and isinstance(yaml.safe_load(v), str):
        return float(v)
    if isinstance(v, list):
        items = [ros_value(x) for x in v]
        if any(isinstance(x, float) for x in items) and all(isinstance(x, (int, float)) and not isinstance(x, bool)
                                                            for x in items):
            items = [float(x) for x in items]
        return items
    return v


def write_params_file(block: dict, folder: Path, base_dir=None) -> Path:
    """``folder``/safety_filter.yaml keyed ``/**/safety_filter`` (an inline library goes to library.yaml:
    a ROS parameter cannot be a list of mappings); file names stay resolvable from ``base_dir``."""
    import yaml

    block = dict(block)
    if "library" in block:                       # the recorded parameters: the library inline
        lib = folder / "library.yaml"
        lib.write_text(yaml.safe_dump({"policies": block.pop("library")}, sort_keys=False))
        block["library_file"] = str(lib)
        cdir = block.get("config_dir")
        if cdir and not os.path.isdir(os.path.expanduser(str(cdir))):
            block.pop("config_dir")              # recorded on another machine: nothing left to resolve there
    if base_dir is not None and "config_dir" not in block:
        block["config_dir"] = str(base_dir)
    path = folder / "safety_filter.yaml"
    path.write_text(yaml.safe_dump({"/**/safety_filter": {"ros__parameters": ros_value(block)}}, sort_keys=False))
    return path


def _msg_class(type_name: str):
    package, _, name = type_name.split("/")
    return getattr(importlib.import_module(f"{package}.msg"), name)


@contextlib.contextmanager
def ros_context(domain_id, localhost: bool):
    """An rclpy context of its own on ``domain_id`` (None: ROS_DOMAIN_ID), signal handlers left alone."""
    import rclpy
    from rclpy.signals import SignalHandlerOptions

    saved = os.environ.get("ROS_AUTOMATIC_DISCOVERY_RANGE")
    if localhost:
        os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"     # read by rcl at init
    ctx = rclpy.Context()
    try:
        rclpy.init(context=ctx, domain_id=domain_id, signal_handler_options=SignalHandlerOptions.NO)
    finally:
        if localhost and saved is None:
            del os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"]
        elif localhost:
            os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = saved
    try:
        yield ctx
    finally:
        rclpy.try_shutdown(context=ctx)


class Session:
    """The replay's node: a publisher per played topic (reliable, depth 100), /clock, and the captured
    /cmd and safety-filter /diagnostics, spun by ``spin(seconds)`` in the calling thread."""

    def __init__(self, ctx, topics, clock: bool):
        from diagnostic_msgs.msg import DiagnosticArray
        from rclpy.executors import SingleThreadedExecutor
        from rclpy.node import Node
        from rclpy.qos import QoSProfile, ReliabilityPolicy
        from rosgraph_msgs.msg import Clock
        from std_msgs.msg import Float64MultiArray

        self.node = Node("plcbf_replay", context=ctx, start_parameter_services=False, enable_rosout=False)
        qos = QoSProfile(depth=100, reliability=ReliabilityPolicy.RELIABLE)
        self.pubs = {t: self.node.create_publisher(_msg_class(TOPIC_TYPES[t]), t, qos) for t in topics}
        self.clock_pub = self.node.create_publisher(Clock, "/clock", 10) if clock else None
        self.Clock = Clock
        self.answers, self.cmds, self.stamps = [], [], []
        self.last_clock = None       # the newest /clock published [ns]
        self.published = []          # (monotonic time, log time) of every message played
        self.subs = [self.node.create_subscription(Float64MultiArray, "/cmd", self._on_cmd, QoSProfile(depth=1000)),
                     self.node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag,
                                                   QoSProfile(depth=1000))]
        self.executor = SingleThreadedExecutor(context=ctx)
        self.executor.add_node(self.node)

    def _on_cmd(self, msg):
        self.cmds.append(tuple(msg.data))

    def _on_diag(self, msg):
        now = time.monotonic()
        for st in msg.status:
            if not st.name.endswith("safety filter"):
                continue
            self.stamps.append(msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec)
            a = parse_answer(now, given({kv.key: kv.value for kv in st.values}))
            if a is not None:
                self.answers.append(a)

    def spin(self, seconds: float) -> None:
        end = time.monotonic() + seconds
        while True:
            left = end - time.monotonic()
            if left <= 0:
                return
            self.executor.spin_once(timeout_sec=min(left, 0.01))

    def tick(self, t_ns: int) -> None:
        from builtin_interfaces.msg import Time

        self.clock_pub.publish(self.Clock(clock=Time(sec=int(t_ns // 10**9), nanosec=int(t_ns % 10**9))))
        self.last_clock = t_ns

    def nominal_value(self, raw: bytes) -> tuple:
        from rclpy.serialization import deserialize_message
        from std_msgs.msg import Float64MultiArray

        return tuple(float(v) for v in deserialize_message(raw, Float64MultiArray).data)

    def unmatched(self) -> list:
        """The replay's topics (and /clock) no subscriber has matched yet."""
        pubs = dict(self.pubs, **({"/clock": self.clock_pub} if self.clock_pub is not None else {}))
        return [t for t, p in pubs.items() if p.get_subscription_count() == 0]

    def close(self):
        self.executor.shutdown(timeout_sec=1.0)
        self.node.destroy_node()


def wait_ready(session, messages, clock: bool, timeout: float, alive) -> None:
    """Until the node subscribes to every played topic, publishes /cmd and /diagnostics to the replay, and has
    published one /diagnostics (with ``clock``: on the replay's /clock, ramped up over PREROLL_S to just
    before the first message, so that its status timer fires); ReplayError after ``timeout`` s."""
    t_first = messages[0][0]
    t_clock = t_first - int(PREROLL_S * 1e9)
    deadline = time.monotonic() + timeout
    inputs_matched = None        # when every input but /clock was matched
    while True:
        unmatched = session.unmatched()
        matched = not unmatched and all(s.get_publisher_count() > 0 for s in session.subs)
        if unmatched == ["/clock"]:
            inputs_matched = inputs_matched or time.monotonic()
            if time.monotonic() - inputs_matched > CLOCK_MATCH_S:
                raise ReplayError(f"the node subscribes to every input but, after {CLOCK_MATCH_S:.0f} s, not to "
                                  "/clock: start it with -p use_sim_time:=true (or leave out --clock)")
        if clock and matched:
            session.tick(t_clock)
            t_clock = min(t_clock + int(0.05e9), t_first - int(0.05e9))
        session.spin(0.05)
        on_clock = [s for s in session.stamps if abs(s - t_clock * 1e-9) < PREROLL_S + 1.0]
        if matched and (on_clock if clock else session.stamps):
            while clock and session.last_clock < t_first - int(0.05e9):     # the rest of the ramp
                session.tick(t_clock)
                t_clock = min(t_clock + int(0.05e9), t_first - int(0.05e9))
                session.spin(0.01)
            break
        if clock and session.stamps and not on_clock and t_clock >= t_first - int(0.05e9):
            raise ReplayError("the node publishes /diagnostics on its own clock, not on the replay's /clock: "
                              "start it with -p use_sim_time:=true (or leave out --clock)")
        problem = alive()
        if problem:
            raise ReplayError(problem)
        if time.monotonic() > deadline:
            what = (f"does not subscribe to {', '.join(unmatched)}" if unmatched
                    else "published no /diagnostics" + (" on the replay's /clock" if clock else ""))
            raise ReplayError(f"no safety_filter node is ready after {timeout:.0f} s: the node {what} (start one: "
                              "ros2 run plcbf_ros safety_filter --ros-args --params-file FILE"
                              f"{' -p use_sim_time:=true' if clock else ''}, or use --spawn)")
    session.answers.clear()      # nothing was sent yet: not answers to the replay's nominals
    session.cmds.clear()


def play(session, messages, rate: float, clock: bool, n_nominals: int, answer_timeout: float, lockstep: bool,
         alive) -> tuple:
    """Publish ``messages`` on schedule, then wait for the answers; (nominal send times, slip [s], wall [s]).

    A message the replay publishes more than SLIP_S late (this process was descheduled, or ``lockstep`` waited
    for an answer) shifts the rest of the schedule: the node gets the recorded spacing, never a catch-up burst.
    ``lockstep``: after each nominal, wait (at most ``answer_timeout``) for its answer before going on (no longer
    once LOCKSTEP_GIVE_UP nominals in a row went unanswered: the node stopped answering)."""
    t_first = messages[0][0]
    sent_at, slip, last_tick, timeouts = [], 0.0, session.last_clock, 0
    w0 = time.monotonic()

    def on_time(t_ns):
        nonlocal w0, slip
        target = w0 + (t_ns - t_first) * 1e-9 / rate
        session.spin(target - time.monotonic())
        behind = time.monotonic() - target
        if behind > SLIP_S:
            w0, slip = w0 + behind, slip + behind

    for t, topic, raw in messages:
        while clock and t - last_tick > CLOCK_STEP_S * 1e9:      # a quiet stretch: tick on
            last_tick += int(CLOCK_STEP_S * 1e9)
            on_time(last_tick)
            session.tick(last_tick)
        on_time(t)
        if clock and t > last_tick:
            session.tick(t)
            last_tick = t
        before = len(session.answers)
        session.pubs[topic].publish(raw)
        session.published.append((time.monotonic(), t))
        if topic != "/nominal_cmd":
            continue
        sent_at.append(time.monotonic())
        if alive():
            raise ReplayError(alive())
        if lockstep and timeouts < LOCKSTEP_GIVE_UP:
            value = session.nominal_value(raw)
            deadline = sent_at[-1] + answer_timeout
            while not any(a.nominal == value for a in session.answers[before:]):
                if time.monotonic() > deadline:
                    timeouts += 1
                    break
                if alive():
                    raise ReplayError(alive())
                session.executor.spin_once(timeout_sec=0.01)
            else:
                timeouts = 0
    wall = time.monotonic() - w0 + slip
    seen, quiet_since = len(session.answers), time.monotonic()
    while len(session.answers) < n_nominals and time.monotonic() - quiet_since < answer_timeout:
        session.spin(0.05)
        if alive():
            raise ReplayError(alive())
        if len(session.answers) != seen:
            seen, quiet_since = len(session.answers), time.monotonic()
    session.spin(0.1)        # the last diagnostics' /cmd, a stray late answer
    return sent_at, slip, wall


def spawn(folder: Path, block: dict, base_dir, clock: bool, env: dict):
    """Start the safety_filter with ``block`` (use_sim_time with ``clock``) the way plcbf-launch starts it, its
    log and parameter files in ``folder``; (process and log, a function saying why it died, or None)."""
    from ..launch.children import start_node
    from ..launch.cli import filter_args

    params = write_params_file(block, folder, base_dir)
    args = filter_args(params) + (["-p", "use_sim_time:=true"] if clock else [])
    proc, log = start_node("safety_filter", args, env, folder)

    def dead():
        if proc.poll() is None:
            return None
        log.flush()
        tail = [ln for ln in (folder / "safety_filter.log").read_text(errors="replace").splitlines() if ln.strip()]
        return (f"the spawned safety_filter exited (code {proc.returncode}): {tail[-1] if tail else 'no output'} "
                f"(log: {folder / 'safety_filter.log'})")

    return (proc, log), dead


def stop(proc) -> None:
    """SIGINT the spawned node and wait for it (SIGKILL if it hangs), as plcbf-launch stops its nodes."""
    from ..launch.children import stop_nodes

    stop_nodes({"safety_filter": proc})
