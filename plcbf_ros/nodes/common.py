"""Helpers shared by the nodes: parameter declaration from the schema, parameters as a nested dict, QoS by
name, the jazzy main loop."""
from __future__ import annotations

import math
import os
import re
import sys

import rclpy
from rcl_interfaces.msg import FloatingPointRange, IntegerRange, ParameterDescriptor
from rclpy.executors import ExternalShutdownException
from rclpy.parameter import Parameter
from rclpy.qos import DurabilityPolicy, HistoryPolicy, QoSProfile, ReliabilityPolicy

from .. import parameters as schema
from .orphan import LAUNCHER_PID_ENV, exit_when_orphaned  # noqa: F401  (LAUNCHER_PID_ENV: launch/children.py)
from ..parameters import DURABILITY_NAMES, QOS_NAMES

INT64_MAX = 2 ** 63 - 1
_STATIC_TYPES = {float: Parameter.Type.DOUBLE, int: Parameter.Type.INTEGER, bool: Parameter.Type.BOOL,
                 str: Parameter.Type.STRING}


def qos_by_name(name: str, key: str, depth: int = 10, durability: str = "volatile",
                durability_key: str = "durability") -> QoSProfile:
    """KEEP_LAST ``depth`` with reliability ``name``; ``transient_local`` (late joiners get the last
    ``depth`` messages) needs ``reliable`` and a transient_local publisher (DDS matches a
    transient_local subscription only with one)."""
    if name not in QOS_NAMES:
        raise ValueError(f"{key}: unknown QoS '{name}' (known: {list(QOS_NAMES)})")
    if durability not in DURABILITY_NAMES:
        raise ValueError(f"{durability_key}: unknown durability '{durability}' (known: {list(DURABILITY_NAMES)})")
    if durability == "transient_local" and name != "reliable":
        raise ValueError(f"{durability_key}: transient_local needs {key} reliable (got {name!r}): "
                         "the stored messages are only guaranteed to reach a reliable reader")
    rel = ReliabilityPolicy.RELIABLE if name == "reliable" else ReliabilityPolicy.BEST_EFFORT
    dur = DurabilityPolicy.VOLATILE if durability == "volatile" else DurabilityPolicy.TRANSIENT_LOCAL
    return QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=depth, reliability=rel, durability=dur)


def declare_defaults(node, defaults: dict) -> None:
    """Declare each parameter not already given (by --params-file overrides)."""
    for name, value in defaults.items():
        if not node.has_parameter(name):
            node.declare_parameter(name, value)


def plain_value(value):
    """A parameter value as plain Python (rclpy gives arrays as array.array)."""
    if isinstance(value, (list, tuple)) or type(value).__name__ == "array":
        return list(value)
    return value


def descriptor(p: schema.Param, managed: bool = False, ranged: bool = True) -> ParameterDescriptor:
    """The ParameterDescriptor of schema entry ``p``: description (with unit), the range where one exists
    (``ranged``), the choices and methods in ``additional_constraints``; read_only unless live (on a
    managed node structural parameters stay writable: they change while unconfigured, and the node refuses
    them while configured); dynamic typing for lists (ROS arrays of ints or doubles) and when not ``ranged``
    (a value the schema refused: declared as given, reported by the start-up / configure validation)."""
    text = re.sub(r"\[([^\]]+)\]\([^)]*\)", r"\1", p.description) + (f" [{p.unit}]" if p.unit else "")
    limits = []
    if p.choices:
        limits.append("one of: " + ", ".join(p.choices))
    if p.has_range:
        limits.append("must be " + schema._bound_text(p))
    if p.methods:
        limits.append("applies to method(s): " + ", ".join(p.methods) + " (others: default only)")
    if not p.live:
        limits.append("changes only while unconfigured (configure applies it)" if managed else
                      "read-only: fixed at start-up (parameters file or -p); restart the node to change it")
    d = ParameterDescriptor(name=p.name, description=text, additional_constraints="; ".join(limits),
                            read_only=not p.live and not managed)
    if p.type is list or not ranged:
        d.dynamic_typing = True
    elif p.has_range and p.type is float:
        d.floating_point_range = [FloatingPointRange(from_value=-math.inf if p.low is None else float(p.low),
                                                     to_value=math.inf if p.high is None else float(p.high),
                                                     step=0.0)]
    elif p.has_range and p.type is int:
        d.integer_range = [IntegerRange(from_value=-INT64_MAX if p.low is None else int(p.low),
                                        to_value=INT64_MAX if p.high is None else int(p.high), step=0)]
    return d


def declare_schema(node, managed: bool = False) -> set:
    """Declare every parameter of parameters.SCHEMA that the node declares, with its default or its
    override (--params-file, -p, parameter_overrides=), integers accepted for doubles, and its descriptor;
    then every other override (``model_params.<name>``; an unknown name is declared too, so that the
    node's validation reports it with the nearest known name). Returns the names the overrides gave."""
    overrides = node._parameter_overrides      # rclpy: {name: Parameter} of this node
    for p in schema.SCHEMA.values():
        if p.declared != "node" or node.has_parameter(p.name):
            continue
        value = plain_value(overrides[p.name].value) if p.name in overrides else p.default
        try:
            value, ranged = schema.check(p.name, value), True
        except schema.ConfigError:
            ranged = False
        if value is None or value == []:         # no value: a parameter declared without one (unset)
            if p.type is list or not ranged:
                node.declare_parameter(p.name, None, descriptor(p, managed, ranged), ignore_override=True)
            else:
                node.declare_parameter(p.name, _STATIC_TYPES[p.type], descriptor(p, managed), ignore_override=True)
        else:
            node.declare_parameter(p.name, value, descriptor(p, managed, ranged), ignore_override=True)
    for name, param in overrides.items():
        if node.has_parameter(name):
            continue
        top = name.split(".")[0]
        if top in schema.SCHEMA and schema.SCHEMA[top].declared == "dotted":
            text = f"'{name[len(top) + 1:]}' of {top}: {schema.SCHEMA[top].description}"
        else:
            text = "not a parameter of this node (reported at start-up)"
        node.declare_parameter(name, param.value, ParameterDescriptor(
            name=name, description=text, dynamic_typing=True, read_only=not managed))
    return set(overrides)


def integers_as_doubles(changes: list) -> list:
    """A pre-set-parameters callback: an integer given for a double parameter of the schema becomes that
    double (``ros2 param set /safety_filter alpha 1``), as in a parameters file."""
    out = []
    for param in changes:
        p = schema.SCHEMA.get(param.name)
        if p is not None and p.type is float and param.type_ == Parameter.Type.INTEGER:
            param = Parameter(param.name, value=float(param.value))
        out.append(param)
    return out


def parameters_as_dict(node, skip=schema.RCLPY_OWN) -> dict:
    """All declared parameters that have a value, dotted names rebuilt into nested dicts (model_params.a_max)."""
    out: dict = {}
    for name, param in node._parameters.items():
        if name in skip or param.value is None:
            continue
        parts = name.split(".")
        d = out
        for p in parts[:-1]:
            d = d.setdefault(p, {})
        d[parts[-1]] = plain_value(param.value)
    return out


def _flatten(prefix, value, out):
    if isinstance(value, dict):
        for k, v in value.items():
            _flatten(f"{prefix}.{k}" if prefix else str(k), v, out)
    else:
        out[prefix] = value


def overrides_from_file(path, node_name: str) -> list:
    """rclpy Parameters from a ROS 2 parameters file block (nested keys become dotted names).

    For in-process use (tests, embedding); processes use ``--ros-args --params-file``.
    """
    from rclpy.parameter import Parameter

    from ..config import load_yaml, node_parameters

    flat: dict = {}
    _flatten("", node_parameters(load_yaml(path), node_name, str(path)), flat)
    return [Parameter(k, value=v) for k, v in flat.items()]


def check_realtime_priority(priority) -> None:
    """ValueError naming the parameter unless ``priority`` is an integer 0..99."""
    if isinstance(priority, bool) or not isinstance(priority, int) or not 0 <= priority <= 99:
        raise ValueError(f"realtime_priority: must be an integer 0..99 (0 = off), got {priority!r}")


def set_realtime_priority(priority, logger=None) -> bool:
    """SCHED_FIFO at ``priority`` (1..99) for every thread of this process: the spin loop and the
    middleware's receive threads (ros2_control's controller manager does the same for its loop).

    Needs CAP_SYS_NICE or an rtprio limit (``ulimit -r``, /etc/security/limits.conf); without it the
    node keeps normal scheduling and logs a warning. 0 leaves scheduling alone. Returns whether applied.
    """
    check_realtime_priority(priority)
    if priority == 0:
        return False
    try:
        for tid in os.listdir("/proc/self/task"):
            os.sched_setscheduler(int(tid), os.SCHED_FIFO, os.sched_param(priority))
        return True
    except (OSError, AttributeError) as exc:
        if logger is not None:
            logger.warn(f"realtime_priority {priority} not applied ({exc}); normal scheduling")
        return False


def now_s(node) -> float:
    return node.get_clock().now().nanoseconds * 1e-9


def make_executor(kind: str = "single"):
    """'single': SingleThreadedExecutor (default). 'events': rclpy's experimental EventsExecutor;
    with the PyPI jazzy wheels it hung here (no callback ran, the process ignored SIGTERM), so it is
    opt-in only."""
    if kind == "events":
        try:
            from rclpy.experimental import EventsExecutor

            return EventsExecutor()
        except ImportError:
            pass
    from rclpy.executors import SingleThreadedExecutor

    return SingleThreadedExecutor()


UNREADABLE = "Unable to convert call argument"     # rclpy's take of a sample it cannot convert


def spin_skipping_unreadable(ex, node) -> None:
    """``ex.spin()``, except that a message rclpy cannot convert (a publisher killed while writing into
    the shared-memory transport; the sample is consumed by then) is logged and skipped instead of ending
    the node (nodes/lean_spin.py does the same for the lean loop). An error raised because the context was
    shut down meanwhile (rclpy's RCLError "the given context is not valid": a SIGINT between the loop's
    check and the wait set) ends the loop as the shutdown does. Any other error still propagates."""
    while ex.context.ok():
        try:
            ex.spin_once(timeout_sec=0.1)
        except RuntimeError as exc:
            if not ex.context.ok():     # shut down (SIGINT) while spin_once built its wait set: a normal end
                return
            if UNREADABLE not in str(exc):
                raise
            node.get_logger().error(f"an unreadable message was skipped ({exc}): a publisher killed while "
                                    "writing?", throttle_duration_sec=2.0)


def params_file_problem(args) -> str | None:
    """What is wrong with a ``--params-file`` of the ROS arguments in ``args`` (sys.argv when None), or
    None: rcl reports a missing or unreadable file as a 16-line RCLError traceback; this says it in one line."""
    args = sys.argv if args is None else list(args)
    for i, a in enumerate(args):
        if a == "--params-file" or a.startswith("--params-file="):
            path = a.partition("=")[2] if "=" in a else (args[i + 1] if i + 1 < len(args) else "")
            if not path:
                return "--params-file: no file given"
            if not os.path.isfile(path):
                return f"--params-file {path}: no such file"
            if not os.access(path, os.R_OK):
                return f"--params-file {path}: not readable"
    return None


def init_or_report(args=None) -> bool:
    """rclpy.init(args); False (after one line on stderr) where the ROS arguments are bad: a missing params
    file, or anything else rcl refuses (its first line, no traceback). The caller then exits with 2.
    A child of plcbf-launch also gets its orphan watchdog (``exit_when_orphaned``)."""
    exit_when_orphaned()
    name = os.path.splitext(os.path.basename(sys.argv[0] or "node"))[0]
    problem = params_file_problem(args)
    if problem is None:
        try:
            rclpy.init(args=args)
            return True
        except RuntimeError as exc:       # rclpy's RCLError: e.g. a params file rcl cannot parse
            problem = str(exc).splitlines()[0] if str(exc) else type(exc).__name__
    print(f"[{name}] startup failed: {problem}", file=sys.stderr, flush=True)
    return False


def spin_main(make_node, args=None, executor="single") -> int:
    """jazzy-style main: init, spin, catch Ctrl-C / external shutdown, destroy, try_shutdown.

    executor: 'single', 'events', 'lean' (nodes/lean_spin.py, spins the node in this thread with
    its ``lean_policy``) or a function node -> one of those (a node parameter).
    """
    if not init_or_report(args):
        return 2
    node = None
    code = 0
    try:
        node = make_node()
        if callable(executor):
            executor = executor(node)
        if executor == "lean":
            from .lean_spin import LeanSpinner

            LeanSpinner(node, getattr(node, "lean_policy", None)).spin()
        else:
            ex = make_executor(executor)
            ex.add_node(node)
            spin_skipping_unreadable(ex, node)
    except (KeyboardInterrupt, ExternalShutdownException):
        pass
    except StartupError as exc:
        # The one report of a start-up error (the node does not log it itself).
        print(f"[{exc.node_name}] startup failed: {exc}", file=sys.stderr, flush=True)
        code = 2
    finally:
        if node is not None:
            close = getattr(node, "close", None)
            if close is not None:
                close()
            node.destroy_node()
        rclpy.try_shutdown()
    return code


class StartupError(RuntimeError):
    """Invalid configuration detected at start-up (message names the parameter)."""

    def __init__(self, node_name: str, message: str):
        super().__init__(message)
        self.node_name = node_name
