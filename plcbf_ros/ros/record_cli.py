"""plcbf-record: record ROS 2 topics to an MCAP file that survives a crash of the recorder.

The topics' message types come from the ROS graph: a topic is subscribed once a publisher of it
appears (the graph is polled every ``--poll`` s), with a QoS that matches its publishers (reliable
unless one of them is best effort, transient local when all of them are). Messages are written by
:class:`~plcbf_ros.ros.recorder.Recorder` into a :class:`~plcbf_ros.ros.bag.BagWriter` (ROS 2
schemas, ``offered_qos_profiles`` channel metadata), which is flushed every ``--flush`` s: a killed
recorder loses at most the messages of the last interval, and ``read_bag(path, recover=True)``
reads the rest. SIGINT and SIGTERM stop the recording and close the file (summary, footer); the
recorder then prints per topic the messages received and written, exit code 0 when they are equal,
1 when not, 2 for bad arguments or an unwritable output.

Parameters: once the safety filter node (``--node``, default ``safety_filter`` in the recorder's
namespace) is in the graph, its parameters are read through its parameter services (ListParameters,
GetParameters; asynchronous: the recording loop never waits for them) and stored as the MCAP metadata
record ``plcbf_ros.run``, the record ``plcbf-launch`` writes, so ``plcbf-replay BAG`` needs no
``--params`` (plcbf_ros.ros.node_params). A node that never answers leaves a bag without the record and a
one-line warning; ``--no-params`` does not ask.
"""
from __future__ import annotations

import argparse
import importlib
import json
import os
import signal
import sys
import time
from typing import Dict, List, Optional

PLCBF_TOPICS = ("state", "obstacles", "friction", "nominal_cmd", "nominal_plan", "nominal_path", "cmd",
                "diagnostics", "safety_filter/selected_policy")   # relative: resolved in the recorder's namespace
COMPRESSIONS = ("none", "lz4", "zstd")
SUBSCRIPTION_DEPTH = 1000
PROG = "plcbf-record"


class _Parser(argparse.ArgumentParser):
    """argparse with one-line errors (exit code 2)."""

    def error(self, message):
        self.exit(2, f"{PROG}: error: {message}\n")


def _positive(text: str) -> float:
    value = float(text)
    if not value > 0:
        raise argparse.ArgumentTypeError(f"must be > 0, got {text}")
    return value


def parse_args(argv: List[str]) -> argparse.Namespace:
    ap = _Parser(prog=PROG, description=(
        "Record ROS 2 topics to MCAP (ROS 2 schemas, publishers' QoS as offered_qos_profiles). "
        "Without --topics (or with --all) records the plcbf topics: " + " ".join(PLCBF_TOPICS) +
        " (relative names: in the recorder's namespace, e.g. --ros-args -r __ns:=/robot1). "
        "Stops on SIGINT/SIGTERM or after --duration; prints received/written per topic; exit 0 when "
        "they are equal, 1 otherwise, 2 on bad arguments."))
    ap.add_argument("-o", "--output", required=True, metavar="FILE.mcap", help="the bag to write (overwritten)")
    ap.add_argument("--topics", nargs="+", default=[], metavar="TOPIC", help="topics to record")
    ap.add_argument("--all", action="store_true", help="record the plcbf topics (also with --topics)")
    ap.add_argument("--duration", type=_positive, metavar="S", help="stop after S seconds (default: on a signal)")
    ap.add_argument("--compression", choices=COMPRESSIONS, default=None,
                    help="chunk compression (default: the best the installed mcap supports)")
    ap.add_argument("--flush", type=_positive, default=0.5, metavar="S",
                    help="finish the chunk and write it to the file every S seconds (default 0.5): what a "
                         "killed recorder can lose")
    ap.add_argument("--chunk-size", type=int, default=1 << 20, metavar="BYTES",
                    help="finish a chunk sooner when it holds this many bytes (default 1 MiB)")
    ap.add_argument("--poll", type=_positive, default=0.5, metavar="S",
                    help="look for publishers of topics not yet subscribed every S seconds (default 0.5)")
    ap.add_argument("--node", default="safety_filter", metavar="NAME",
                    help="the safety filter node whose parameters are stored in the bag (MCAP metadata "
                         "'plcbf_ros.run', read by plcbf-replay; default safety_filter, relative names in the "
                         "recorder's namespace)")
    ap.add_argument("--no-params", action="store_true", help="do not read or store the node's parameters")
    args = ap.parse_args(argv)
    if args.chunk_size <= 0:
        ap.error(f"argument --chunk-size: must be > 0, got {args.chunk_size}")
    names = list(args.topics) + (list(PLCBF_TOPICS) if args.all or not args.topics else [])
    args.names = list(dict.fromkeys(names))
    return args


def message_class(type_name: str):
    """The rclpy message class of 'pkg/msg/Type' (ImportError/AttributeError when not installed)."""
    from .bag import split_type

    package, name = split_type(type_name)
    return getattr(importlib.import_module(f"{package}.msg"), name)


def matching_qos(publishers):
    """A subscription QoS every publisher in ``publishers`` (rclpy TopicEndpointInfo) matches."""
    from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

    offered = [info.qos_profile for info in publishers]
    reliable = all(q.reliability == ReliabilityPolicy.RELIABLE for q in offered)
    latched = bool(offered) and all(q.durability == DurabilityPolicy.TRANSIENT_LOCAL for q in offered)
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=SUBSCRIPTION_DEPTH,
                      reliability=ReliabilityPolicy.RELIABLE if reliable else ReliabilityPolicy.BEST_EFFORT,
                      durability=DurabilityPolicy.TRANSIENT_LOCAL if latched else DurabilityPolicy.VOLATILE)


class TopicWatch:
    """Subscribes the recorder to each wanted topic once the graph shows a publisher of it."""

    def __init__(self, recorder, names: List[str]):
        self.recorder = recorder
        self.pending = {recorder.resolve_topic_name(n): n for n in names}   # resolved -> as given
        self.types: Dict[str, str] = {}
        self.unusable: Dict[str, str] = {}

    def poll(self) -> None:
        for topic in list(self.pending):
            publishers = self.recorder.get_publishers_info_by_topic(topic)
            if not publishers:
                continue
            del self.pending[topic]
            types = sorted({info.topic_type for info in publishers})
            try:
                cls = message_class(types[0])
            except (ImportError, AttributeError, ValueError) as err:
                self.unusable[topic] = f"type {types[0]} not installed ({type(err).__name__})"
                _say(f"not recording {topic}: {self.unusable[topic]}")
                continue
            qos = matching_qos([p for p in publishers if p.topic_type == types[0]])
            self.recorder.subscribe(topic, cls, qos)
            self.types[topic] = types[0]
            extra = f" (also published as {', '.join(types[1:])}: not recorded)" if len(types) > 1 else ""
            _say(f"recording {topic} [{types[0]}] {qos.reliability.name.lower()}, "
                 f"{qos.durability.name.lower()}{extra}")


def _say(line: str) -> None:
    print(f"{PROG}: {line}", file=sys.stderr, flush=True)


class _Stop:
    """Set by SIGINT/SIGTERM; the previous handlers come back with restore()."""

    def __init__(self):
        self.signal: Optional[int] = None
        self._saved = {s: signal.signal(s, self._on) for s in (signal.SIGINT, signal.SIGTERM)}

    def _on(self, signum, _frame):
        self.signal = signum

    def restore(self) -> None:
        for s, handler in self._saved.items():
            signal.signal(s, handler)


class NodeParameters:
    """Stores the safety filter node's parameters in the bag once its parameter services answered."""

    def __init__(self, recorder, name: str):
        from .node_params import ParameterFetch, node_fqn

        self.recorder = recorder
        self.fqn = node_fqn(recorder, name)
        self.fetch = ParameterFetch(recorder, self.fqn, on_done=self._store)
        self.stored: Optional[dict] = None
        self.record: Optional[dict] = None
        self.changed: List[dict] = []      # live changes after the values were stored
        from rcl_interfaces.msg import ParameterEvent
        from rclpy.qos import qos_profile_parameter_events

        recorder.create_subscription(ParameterEvent, "/parameter_events", self._on_event, qos_profile_parameter_events)

    def _on_event(self, event) -> None:
        """A parameter of the node changed after it was stored: warn, and name it in the record."""
        from rclpy.parameter import parameter_value_to_python

        from .node_params import RUN_METADATA

        if self.record is None or event.node != self.fqn:
            return
        for p in [*event.new_parameters, *event.changed_parameters, *event.deleted_parameters]:
            value = parameter_value_to_python(p.value)
            self.changed.append({"name": p.name, "value": value,
                                 "stamp_s": event.stamp.sec + 1e-9 * event.stamp.nanosec})
            _say(f"warning: parameter {p.name} of {self.fqn} changed during the recording (to {value!r}): the bag "
                 "keeps the values read at the start, commands after the change replay as differences")
        self.recorder.bag.add_metadata(RUN_METADATA, {**self.record,
                                                      "changed_during_recording": json.dumps(self.changed)})
        self.recorder.bag.flush()

    def _store(self, values: dict) -> None:
        from .node_params import RUN_METADATA, filter_parameters, inline_library, record_of

        block = filter_parameters(values)
        missing = inline_library(block, block.get("config_dir") or None)
        self.record = record_of(self.fqn, block)
        self.recorder.bag.add_metadata(RUN_METADATA, self.record)
        self.recorder.bag.flush()
        self.stored = block
        library = ("library inlined" if "library" in block else
                   f"library_file stored by name: {missing}" if missing else "no library")
        _say(f"stored {len(values)} parameters of {self.fqn} (model {block.get('model')}, {library}) "
             "in the bag's metadata 'plcbf_ros.run'")

    def warning(self) -> Optional[str]:
        """Why nothing was stored, or None."""
        if self.stored is not None:
            return None
        if self.fetch.seen_at is None:
            return f"node {self.fqn} never seen: no parameters stored (plcbf-replay needs --params)"
        return (f"node {self.fqn} did not answer its parameter services ({self.fetch.requests} requests): "
                "no parameters stored (plcbf-replay needs --params)")


def record(recorder, watch: TopicWatch, stop: _Stop, duration: Optional[float], flush_s: float,
           poll_s: float, params: Optional[NodeParameters] = None) -> float:
    """Spin the recorder (rclpy's SingleThreadedExecutor) until a signal or ``duration``, flushing the bag
    every ``flush_s`` and polling the graph every ``poll_s`` (and ``params``: the node's parameters, read
    without waiting for them); returns the seconds recorded."""
    from rclpy.executors import SingleThreadedExecutor

    executor = SingleThreadedExecutor(context=recorder.context)
    executor.add_node(recorder)
    start = time.monotonic()
    next_flush, next_poll = start + flush_s, start
    try:
        while stop.signal is None and (duration is None or time.monotonic() - start < duration):
            now = time.monotonic()
            if params is not None and not params.fetch.done and (now >= next_poll or params.fetch.busy):
                params.fetch.poll()
            if now >= next_poll:
                watch.poll()
                next_poll = now + poll_s
            if now >= next_flush:
                recorder.bag.flush()
                next_flush = now + flush_s
            executor.spin_once(timeout_sec=min(0.05, flush_s, poll_s))
    finally:
        executor.remove_node(recorder)
        executor.shutdown(timeout_sec=1.0)
    return time.monotonic() - start


def report(path: str, recorder, watch: TopicWatch, seconds: float) -> bool:
    """Print per topic received and written; True when they are equal for every topic."""
    received, written = recorder.received, recorder.written
    topics = list(dict.fromkeys([*watch.types, *watch.pending, *watch.unusable]))
    size = os.path.getsize(path) if os.path.exists(path) else 0
    print(f"{PROG}: wrote {path}: {sum(written.values())} messages on {len(written)} topics, "
          f"{size} bytes, {seconds:.1f} s")
    width = max([len(t) for t in topics] + [5])
    for topic in topics:
        note = ("  (no publisher seen)" if topic in watch.pending else
                f"  ({watch.unusable[topic]})" if topic in watch.unusable else "")
        print(f"  {topic:<{width}}  received {received.get(topic, 0)}  written {written.get(topic, 0)}{note}")
    for error in recorder.errors:
        print(f"{PROG}: write error: {error}", file=sys.stderr)
    return all(received.get(t, 0) == written.get(t, 0) for t in topics)


def main(argv: Optional[List[str]] = None) -> int:
    argv = sys.argv[1:] if argv is None else list(argv)
    import rclpy
    from rclpy.signals import SignalHandlerOptions
    from rclpy.utilities import remove_ros_args

    from .bag import BagError
    from .recorder import Recorder

    args = parse_args(remove_ros_args(argv))
    stop = _Stop()
    context = rclpy.Context()
    rclpy.init(args=[PROG, *argv], context=context, signal_handler_options=SignalHandlerOptions.NO)
    recorder = None
    try:
        try:
            recorder = Recorder(args.output, {}, compression=args.compression, chunk_size=args.chunk_size,
                                node_name="plcbf_record", context=context)
            watch = TopicWatch(recorder, args.names)
            recorder.bag.flush()            # magic and header on disk before the first message
        except Exception as err:            # unwritable output, rclpy's invalid topic name errors
            text = str(err).splitlines()[0] if str(err) else ""
            print(f"{PROG}: error: {text if isinstance(err, BagError) else f'{type(err).__name__}: {text}'}",
                  file=sys.stderr)
            if recorder is not None:        # no empty bag left behind
                recorder.bag.close()
                os.remove(args.output)
            return 2
        _say(f"recording to {args.output}: {', '.join(watch.pending)} (flush every {args.flush:g} s; "
             "SIGINT/SIGTERM to stop)")
        params = None if args.no_params else NodeParameters(recorder, args.node)
        seconds = record(recorder, watch, stop, args.duration, args.flush, args.poll, params)
        warning = params.warning() if params is not None else None
        if warning:
            _say(f"warning: {warning}")
        recorder.close()
        return 0 if report(args.output, recorder, watch, seconds) else 1
    finally:
        if recorder is not None:
            recorder.bag.close()
            recorder.destroy_node()
        rclpy.try_shutdown(context=context)
        stop.restore()


if __name__ == "__main__":
    sys.exit(main())
