"""SafetyFilterBody: what the plain and the managed safety_filter nodes share (the node's interface and
behaviour are described in nodes/safety_filter.py): parameter declaration and validation, the input
subscriptions and their supervision (runtime.py), the filter step per nominal command, the outputs and
/diagnostics. SafetyFilterNode (safety_filter.py) and LifecycleSafetyFilterNode
(safety_filter_lifecycle.py) mix it into an rclpy Node or a lifecycle Node.
"""
from __future__ import annotations

import collections
import gc
import os
import time

import numpy as np
from diagnostic_msgs.msg import DiagnosticArray
from nav_msgs.msg import Path
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import JointState, PointCloud2
from rcl_interfaces.msg import SetParametersResult
from std_msgs.msg import Float64, Float64MultiArray, String
from std_srvs.srv import SetBool
from visualization_msgs.msg import MarkerArray

from .. import parameters as schema
from ..config import ConfigError, build_filter, NODE_ONLY_KEYS
from ..core.status import Status
from ..ros import conversions as conv
from ..runtime import (DeadlineMonitor, Decision, FilterRuntime, Plausibility, StatusLog, decision_values,
                       diagnostic_keys, every_key, status_line)
from .common import (StartupError, declare_schema, integers_as_doubles, now_s, parameters_as_dict, plain_value,
                     qos_by_name, set_realtime_priority)

# The node's own parameters and their defaults, and the ones ``ros2 param set`` may change while the node
# runs (filter values swapped into the compiled step, same shapes, no recompilation; node settings): views
# of the one parameter table, plcbf_ros/parameters.py (a new parameter is one entry there).
NODE_DEFAULTS = {n: schema.SCHEMA[n].default for n in schema.names("node", declared="node")}
PLAUSIBILITY_KEYS = ("position_max", "speed_max", "obstacle_radius_max", "obstacle_speed_max", "friction_min",
                     "friction_max")
LIVE_FILTER_KEYS = schema.names("filter", live=True) + schema.names("method", live=True)
LIVE_NODE_KEYS = schema.names("node", live=True)
LIVE_KEYS = LIVE_FILTER_KEYS + LIVE_NODE_KEYS

NEWEST_QUEUE_DEPTH = 1000          # nominal subscription depth under 'newest' ('every': 10)
RATE_WINDOW_S = 1.0                # node time over which nominal_rate_hz / answer_rate_hz are counted

_REASON_STATUS = {"bad_names": Status.BAD_NAMES, "bad_size": Status.BAD_SIZE, "bad_layout": Status.BAD_SIZE,
                  "bad_cloud": Status.BAD_CLOUD, "non_finite": None}


def jax_shapes(tree) -> list:
    """(shape, dtype) of every leaf of a parameter tree (what a compiled step depends on)."""
    import jax

    return [(np.shape(v), np.asarray(v).dtype) for v in jax.tree_util.tree_leaves(tree)] + \
        [jax.tree_util.tree_structure(tree)]


METHOD_TITLES = {"pl_cbf": "PL-CBF", "pcbf": "PCBF", "mps": "MPS", "gatekeeper": "gatekeeper",
                 "backup_cbf": "Backup CBF", "mi_mpc": "MI-MPC"}


class SafetyFilterBody:
    """Everything of the safety_filter node but its start-up order (a mixin for an rclpy Node).

    ``_load`` reads and validates the parameters, builds the filter and JIT-compiles it; ``_open``
    creates the publishers (with ``create_publisher``: plain or lifecycle ones), the ~/enable service,
    the subscriptions and the status timer; ``_close`` destroys them and releases the filter.
    SafetyFilterNode runs all three in ``__init__``, the managed node (safety_filter_lifecycle.py) in its
    configure / cleanup transitions.
    """

    def _declare(self):
        """Every parameter of the schema declared with its descriptor (nodes/common.py declare_schema)."""
        self._given = declare_schema(self, managed=getattr(self, "managed", False))
        self.add_pre_set_parameters_callback(integers_as_doubles)
        self.filter = self.runtime = None
        self.active = True             # the managed node answers nominal commands only while active
        self.defer_extras = False      # set by main() when the lean loop spins the node
        self._extras, self._owned = [], []
        self.add_on_set_parameters_callback(self._on_set_parameters)

    def _load(self):
        """Parameters -> validated filter, runtime, JIT warm-up; StartupError naming the key otherwise."""
        params = parameters_as_dict(self)
        self.cfg = {k: params[k] for k in NODE_DEFAULTS}
        self.sensing_range = float(params.get("sensing_range") or 0.0)   # a filter key the markers draw too
        try:
            self._validate_node_params()
            core_cfg = {k: v for k, v in params.items() if k not in NODE_ONLY_KEYS}
            # rclpy does not tell a node its params file: plcbf-launch passes that file's folder as config_dir.
            filt = build_filter(core_cfg, base_dir=self.cfg["config_dir"] or None, extra_keys=NODE_ONLY_KEYS)
            timeouts = {k: float(self.cfg[f"{k}_timeout"]) for k in ("state", "obstacles", "friction", "nominal")}
            fb = params.get("fallback_command")
            runtime = FilterRuntime(filt, timeouts, self.cfg["fallback_mode"], fb, mode=self.cfg["mode"],
                                    predict_state=self.cfg["predict_state_to_now"],
                                    plausibility=Plausibility(**{k: self.cfg[k] for k in PLAUSIBILITY_KEYS}),
                                    clock_jump_threshold=self._forward_jump_threshold(),
                                    stale_state_rule=self.cfg["stale_state_rule"],
                                    robot_cmd_timeout=float(self.cfg["robot_cmd_timeout"]))
            monitor = DeadlineMonitor(self.cfg["control_period"], self.cfg["stall_periods"],
                                      keepalive=float(self.cfg["status_period"]))
        except (ConfigError, ValueError) as exc:
            msg = str(exc)
            if all(k.split(".")[0] in NODE_ONLY_KEYS for k in self._given):   # nothing from a params file at all
                name = self.get_name()
                msg += (f" (no filter parameters reached node '{self.get_fully_qualified_name()}': a --params-file "
                        f"block must be keyed '/**/{name}' (any namespace) or by this fully qualified name)")
            raise StartupError(self.get_name(), msg) from None
        self._core_cfg, self.filter, self.runtime, self.deadlines = core_cfg, filt, runtime, monitor
        model = self.filter.spec.model
        self.state_names = list(model.state_names)
        # JIT warm-up before anything is subscribed: the first real command is not late.
        self._t_jit = time.perf_counter()
        self.get_logger().info(f"compiling the filter step (JIT warm-up, {len(self.filter.policy_names)} policies)")
        self.filter.step(np.zeros(model.n), self.filter.empty_snapshot(), np.zeros(model.m))
        self.runtime.fallback(Status.NO_STATE, "warm-up")
        # Load every input and output type's C type support now (rclpy does it lazily at the first publish:
        # a one-off ~0.3 s stall that delayed the first real commands).
        sample = self.filter.step(np.zeros(model.n), self.filter.empty_snapshot(), np.zeros(model.m))[1]
        pos = self.filter.rollout_positions(sample)
        for msg in (conv.command_to_msg(np.zeros(model.m)), String(data="warm-up"), DiagnosticArray(),
                    conv.rollout_markers(pos, 0, list(self.filter.policy_names), "map", None),
                    conv.path_from_positions(pos[0], "map", None), JointState(), PointCloud2(), Float64()):
            deserialize_message(serialize_message(msg), type(msg))
        self.filter.reset()          # the warm-up steps must not leave a commitment behind (gatekeeper)
        # Everything allocated so far (JAX, compiled functions) is long-lived: keep the cyclic GC
        # from re-scanning it on every full collection (those scans were the step-time spikes).
        gc.collect()
        gc.freeze()

    def _forward_jump_threshold(self) -> float:
        """clock_jump_threshold under sim time; 0 on the system clock, where a long gap between callbacks
        is a stalled process, not a jump (its inputs then go stale by their timeouts)."""
        sim = self.get_parameter("use_sim_time").value if self.has_parameter("use_sim_time") else False
        return float(self.cfg["clock_jump_threshold"]) if sim else 0.0

    def _open(self, create_publisher):
        """Publishers (from ``create_publisher``), ~/enable, subscriptions, status timer, then RT priority."""
        pubs = [create_publisher(Float64MultiArray, self.cfg["cmd_topic"], 10),
                self.create_publisher(DiagnosticArray, "/diagnostics", 10),    # also says 'inactive'
                create_publisher(String, "~/selected_policy", 10), create_publisher(MarkerArray, "~/rollouts", 1),
                create_publisher(Path, "~/selected_rollout", 1),
                create_publisher(Float64MultiArray, "~/shadow_cmd", 10)]
        self.pub_cmd, self.pub_diag, self.pub_sel, self.pub_markers, self.pub_path, self.pub_shadow = pubs
        self._cmd_msg = conv.command_to_msg(np.zeros(self.filter.m))     # refilled for every command
        q = {k: qos_by_name(self.cfg[f"{k}_qos"], f"{k}_qos") for k in ("state", "obstacles", "friction", "nominal")}
        q["obstacles"] = qos_by_name(self.cfg["obstacles_qos"], "obstacles_qos",
                                     durability=self.cfg["obstacles_durability"], durability_key="obstacles_durability")
        perception = [
            self.create_subscription(JointState, self.cfg["state_topic"], self._on_state, q["state"]),
            self.create_subscription(PointCloud2, self.cfg["obstacles_topic"], self._on_obstacles, q["obstacles"]),
            self.create_subscription(Float64, self.cfg["friction_topic"], self._on_friction, q["friction"]),
            self.create_subscription(Float64MultiArray, self.cfg["plan_topic"], self._on_plan, q["nominal"]),
            self.create_subscription(Path, self.cfg["path_topic"], self._on_path, q["nominal"])]
        # 'newest' takes the whole queue on every answer: a deep one costs nothing and lets the node count every
        # nominal it skips (with 10, a burst beyond 10 was discarded by the middleware unseen)
        depth = NEWEST_QUEUE_DEPTH if self.cfg["overload_policy"] == "newest" else 10
        nominal = self.create_subscription(Float64MultiArray, self.cfg["nominal_topic"], self._on_nominal,
                                           qos_by_name(self.cfg["nominal_qos"], "nominal_qos", depth=depth))
        self._nominal_sub = nominal
        self.nominal_received = self.nominal_dropped = 0
        self._received_times, self._answer_times = collections.deque(), collections.deque()
        self._state_frame = self.cfg["frame_id"]
        # For the lean spin loop (nodes/lean_spin.py): inputs first and only their newest message,
        # then every nominal command in order.
        self.lean_policy = {**{s: (1, True) for s in perception}, nominal: (2, False)}
        self._owned = [(self._destroy_publisher, p) for p in pubs] + \
            [(self.destroy_subscription, s) for s in perception + [nominal]] + [
            (self.destroy_service, self.create_service(SetBool, "~/enable", self._on_enable)),
            (self.destroy_timer, self.create_timer(float(self.cfg["status_period"]), self._on_timer))]
        self._last_markers = -np.inf
        self._status_log = StatusLog()
        self._extras = []
        # Last: every thread (ours and the middleware's) exists now.
        self.realtime = set_realtime_priority(self.cfg["realtime_priority"], self.get_logger())
        model = self.filter.spec.model
        loop = "single (managed node)" if getattr(self, "managed", False) else self.cfg["executor"]
        self.get_logger().info(
            f"ready: model '{model.name}', {len(self.filter.policy_names)} policies {list(self.filter.policy_names)}, "
            f"horizon {self.filter.spec.horizon_steps} x {self.filter.spec.dt} s, QP '{self.filter.spec.qp_backend}', "
            f"{loop} loop{', SCHED_FIFO %d' % self.cfg['realtime_priority'] if self.realtime else ''}"
            f" (compiled in {time.perf_counter() - self._t_jit:.1f} s)")

    def _destroy_publisher(self, pub):
        self.destroy_publisher(pub)

    def _close(self):
        """Destroy what ``_open`` created and release the filter (the node keeps its parameters)."""
        for destroy, entity in reversed(self._owned):
            destroy(entity)
        self._owned, self._extras, self.lean_policy = [], [], {}
        self.filter = self.runtime = None
        gc.unfreeze()
        gc.collect()

    def _validate_node_params(self):
        """Each node key by the schema (parameters.check), then what spans keys or needs the file system."""
        for k in NODE_DEFAULTS:
            self.cfg[k] = schema.check(k, self.cfg[k])
        for k in schema.INPUTS:
            qos_by_name(self.cfg[f"{k}_qos"], f"{k}_qos")
        qos_by_name(self.cfg["obstacles_qos"], "obstacles_qos", durability=self.cfg["obstacles_durability"],
                    durability_key="obstacles_durability")
        cdir = self.cfg["config_dir"]
        if cdir and not os.path.isdir(os.path.expanduser(cdir)):
            raise ConfigError(f"config_dir: must be an existing folder or '' (none), got {cdir!r}")
        v = self.cfg["clock_jump_threshold"]
        if 0 < v <= self.cfg["status_period"]:
            raise ConfigError(f"clock_jump_threshold: must exceed status_period ({self.cfg['status_period']} s: "
                              f"the status timer alone calls the node that often), got {v!r}")

    # ------------------------------------------------------------------ mode and live parameters
    def _set_mode(self, mode: str, why: str) -> None:
        if mode != self.runtime.mode:
            note = "" if mode == "filter" else ": commands are NOT filtered" if mode == "pass_through" else \
                ": cmd carries the nominal, ~/shadow_cmd the filtered command"
            self.get_logger().warn(f"mode {self.runtime.mode} -> {mode} ({why}){note}")
            self.runtime.mode = mode

    def _on_enable(self, request, response):
        """~/enable: false passes the nominal through unfiltered, true returns to the ``mode`` parameter."""
        self._set_mode(self.cfg["mode"] if request.data else "pass_through", "~/enable")
        response.success = True
        response.message = f"mode {self.runtime.mode}"
        return response

    def _on_set_parameters(self, changes):
        """Validate a run-time parameter change like at start-up; apply it or reject it with the reason.

        rclpy has already refused read-only parameters and values outside a descriptor's range; each value
        is checked by the schema here, then (while configured) the live ones by rebuilding the filter."""
        new = {p.name: plain_value(p.value) for p in changes}
        try:
            for k, v in new.items():
                if k in schema.SCHEMA and v is not None:
                    new[k] = schema.check(k, v)
        except ConfigError as exc:
            return SetParametersResult(successful=False, reason=str(exc))
        if self.filter is None:       # an unconfigured managed node: 'configure' validates the rest
            return SetParametersResult(successful=True)
        refused = [k for k in new if k not in LIVE_KEYS]
        if refused:
            return SetParametersResult(successful=False, reason=(
                f"{refused[0]}: cannot change while running (only {list(LIVE_KEYS)} can: the others change the "
                "compiled step's structure or the topics); restart the node with the new value"))
        cfg = dict(self.cfg, **{k: v for k, v in new.items() if k in LIVE_NODE_KEYS})
        saved, self.cfg = self.cfg, cfg
        try:
            self._validate_node_params()
            params = None
            if any(k in LIVE_FILTER_KEYS for k in new):
                candidate = dict(self._core_cfg, **{k: v for k, v in new.items() if k in LIVE_FILTER_KEYS})
                params = build_filter(candidate, base_dir=self.cfg["config_dir"] or None,
                                      extra_keys=NODE_ONLY_KEYS).params
                old_leaves = jax_shapes(self.filter.params)
                if jax_shapes(params) != old_leaves:
                    raise ConfigError(f"{sorted(new)[0]}: the new value changes the step's array shapes")
        except (ConfigError, ValueError) as exc:
            self.cfg = saved
            return SetParametersResult(successful=False, reason=str(exc))
        if params is not None:
            self.filter.params = params
            self._core_cfg.update({k: v for k, v in new.items() if k in LIVE_FILTER_KEYS})
        for key in ("state", "obstacles", "friction", "nominal"):
            self.runtime.timeouts[key] = float(self.cfg[f"{key}_timeout"])
        self.runtime.clock_jump_threshold = self._forward_jump_threshold()
        if "mode" in new:
            self._set_mode(self.cfg["mode"], "parameter 'mode'")
        self.get_logger().info(f"parameters changed: {new}")
        return SetParametersResult(successful=True)

    # ------------------------------------------------------------------------------ inputs
    def _time(self):
        t = now_s(self)
        return None if t <= 0.0 else t    # sim time not started: do nothing

    def _input_error(self, key, exc: conv.MessageError, default: Status):
        status = _REASON_STATUS.get(exc.reason) or default
        self.runtime.on_input_error(key, status, str(exc))
        self.get_logger().error(f"{key}: {exc}", throttle_duration_sec=float(self.cfg["warn_throttle"]))

    def _on_state(self, msg):
        t = self._time()
        if t is None:
            return
        stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
        try:
            self.runtime.on_state(conv.state_from_joint_state(msg, self.state_names), t, stamp)
            self._state_frame = msg.header.frame_id or self.cfg["frame_id"]    # markers go in the state's frame
        except conv.MessageError as exc:
            self._input_error("state", exc, Status.NONFINITE_STATE)

    def _on_obstacles(self, msg):
        t = self._time()
        if t is None:
            return
        try:
            stamp = msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec
            self.runtime.on_obstacles(conv.obstacles_from_cloud(msg), t, stamp)
        except conv.MessageError as exc:
            self._input_error("obstacles", exc, Status.NONFINITE_SNAPSHOT)

    def _on_friction(self, msg):
        t = self._time()
        if t is not None:
            self.runtime.on_friction(float(msg.data), t)

    def _on_plan(self, msg):
        t = self._time()
        if t is None:
            return
        try:
            self.runtime.on_plan(conv.plan_from_msg(msg, self.filter.m), t)
        except conv.MessageError as exc:
            self.get_logger().error(f"nominal_plan ignored: {exc}", throttle_duration_sec=float(self.cfg["warn_throttle"]))

    def _on_path(self, msg):
        t = self._time()
        if t is None:
            return
        try:
            self.runtime.on_path(conv.path_from_msg(msg, len(self.filter.spec.model.position_indices)), t)
        except conv.MessageError as exc:
            self.get_logger().error(f"nominal_path ignored: {exc}", throttle_duration_sec=float(self.cfg["warn_throttle"]))

    def _sent_time(self, info, t: float) -> float:
        """When a nominal was sent, on the node clock: its DDS source timestamp on the system clock (the
        same host's clock as the node's), else (sim time, no timestamp, one from another clock) ``t``."""
        try:
            ns = int(info["source_timestamp"]) if info is not None else 0
        except (KeyError, TypeError, ValueError):
            ns = 0
        if ns <= 0 or (self.has_parameter("use_sim_time") and self.get_parameter("use_sim_time").value):
            return t
        sent = ns * 1e-9
        return sent if t - 3600.0 < sent <= t + 0.01 else t

    def _newest_nominal(self, msg, sent_times=None):
        """Overload policy 'newest': take every nominal already queued behind ``msg`` and keep the newest
        (a stale command is never filtered after a newer one exists). Returns (message, how many skipped);
        ``sent_times`` (a list) gets the message info of every message taken (oldest first)."""
        skipped = 0
        if self.cfg["overload_policy"] == "newest":
            handle = self._nominal_sub.handle
            while True:
                try:
                    with handle:
                        taken = handle.take_message(Float64MultiArray, False)
                except RuntimeError as exc:       # an unreadable sample (lean_spin.py): skip it, keep msg
                    self.lean_take_error(self._nominal_sub, exc)
                    break
                if taken is None:
                    break
                msg, skipped = taken[0], skipped + 1
                if sent_times is not None:
                    sent_times.append(taken[1] if len(taken) > 1 else None)
        return msg, skipped

    def _count_nominals(self, t: float, received: int, skipped: int) -> dict:
        """Received/dropped counters and the rates over the last RATE_WINDOW_S of node time."""
        self.nominal_received += received
        self.nominal_dropped += skipped
        rx, ans = self._received_times, self._answer_times
        rx.extend([t] * received)
        ans.append(t)
        for q in (rx, ans):
            while q and (q[0] <= t - RATE_WINDOW_S or q[0] > t):     # > t: the clock jumped back
                q.popleft()
        return {"nominal_received": self.nominal_received, "nominal_dropped": self.nominal_dropped,
                "nominal_dropped_now": skipped, "nominal_rate_hz": len(rx) / RATE_WINDOW_S,
                "answer_rate_hz": len(ans) / RATE_WINDOW_S}

    def _on_nominal(self, msg, info):
        t_in = time.perf_counter()
        t = self._time()
        if t is None or not self.active:      # an inactive managed node publishes no cmd
            return
        infos = [info]
        msg, skipped = self._newest_nominal(msg, infos)
        load = self._count_nominals(t, 1 + skipped, skipped)
        sent = [self._sent_time(i, t) for i in infos]      # the answered one last, the skipped ones before
        load["_deadline"] = (sent[-1], sent[:-1])
        try:
            u_nom = conv.command_from_msg(msg, self.filter.m)
        except conv.MessageError as exc:
            self.get_logger().error(f"nominal_cmd: {exc}", throttle_duration_sec=float(self.cfg["warn_throttle"]))
            u_nom = None
        try:
            d = self.runtime.on_nominal(u_nom, t)
        except Exception as exc:  # last line of defence: never die, never publish NaN
            d = Decision(self.runtime.fallback_command.copy(), Status.INTERNAL_ERROR, f"runtime raised {exc!r}",
                         fallback=True)
        self._publish(d, t_in, load)

    def _on_timer(self):
        t = self._time()
        if t is None:
            return
        if not self.active:
            self.pub_diag.publish(self._diagnostics(Status.OK, "inactive (lifecycle): no cmd published", None))
            return
        decision, status, detail = self.runtime.periodic(t)
        if status == Status.WAITING_FOR_NOMINAL:      # name the topic: a planner on another one is the usual cause
            detail = detail.replace("nominal command", f"nominal command on {self._nominal_sub.topic_name}", 1)
        if decision is not None:
            self._publish(decision)
        else:
            self.pub_diag.publish(self._diagnostics(status, detail, None))

    # ----------------------------------------------------------------------------- outputs
    def _publish(self, d: Decision, t_in: float | None = None, load: dict | None = None):
        """Publish cmd first (it is what matters), then diagnostics and visualisation.

        ``t_in``: perf_counter at the nominal callback's entry; the diagnostics then carry
        ``node_latency_ms``, receipt to cmd published (conversion, checks, filter step, publish).
        ``load``: the nominal counters and rates at this answer (_count_nominals).
        """
        u = np.asarray(d.u, float)
        if u.shape != (self.filter.m,) or not np.all(np.isfinite(u)):
            # the last guard: reported as what it is, not as the decision it replaced
            d.status, d.fallback, d.policy = Status.INTERNAL_ERROR, True, None
            d.detail = f"last-resort guard: command {np.array2string(u, precision=3)} not {self.filter.m} finite values; " \
                       "fallback_command published"
            u = self.runtime.fallback_command.copy()
        self.pub_cmd.publish(conv.command_to_msg(u, self._cmd_msg))
        t_pub = now_s(self)
        sent, skipped = (load or {}).pop("_deadline", (None, ()))
        timing = self.deadlines.on_command(t_pub, sent, skipped, d.solve_ms if d.info is not None else None)
        load = {**(load or {}), **timing}
        latency = None if t_in is None else (time.perf_counter() - t_in) * 1e3
        if d.shadow_u is not None:
            self.pub_shadow.publish(conv.command_to_msg(d.shadow_u))
        if self.defer_extras:
            self._extras.append((d, u, latency, load))
        else:
            self._run_extras(d, u, latency, load)

    def lean_take_error(self, sub, exc) -> None:
        """A message rclpy could not convert (a publisher killed mid-write): skipped and counted."""
        self.messages_unreadable = getattr(self, "messages_unreadable", 0) + 1
        self.get_logger().error(f"an unreadable message on {sub.topic_name} was skipped ({exc}); "
                                f"{self.messages_unreadable} so far (a publisher killed while writing?)",
                                throttle_duration_sec=float(self.cfg["warn_throttle"]))

    # Deferred diagnostics (lean spin loop): run when no input is waiting, in arrival order.
    def lean_pending(self) -> bool:
        return bool(self._extras)

    def lean_idle(self) -> None:
        while self._extras:
            self._run_extras(*self._extras.pop(0))

    def _run_extras(self, d: Decision, u, latency=None, load=None):
        try:
            self._publish_extras(d, u, latency, load)
        except Exception as exc:   # diagnostics/markers must never take the node down
            self.get_logger().error(f"diagnostics/visualisation failed: {exc!r}", throttle_duration_sec=2.0)

    def _publish_extras(self, d: Decision, u, latency=None, load=None):
        what = decision_values(d, u, self.filter.policy_names)
        what.update(load or {})
        if "stall_s" in what:        # a named event: logged once, and in this command's /diagnostics
            self.get_logger().warn(f"STALL: {self.deadlines.stalls[-1].describe()} (> {self.deadlines.stall_after:g} s"
                                   f" = stall_periods x control_period); {self.deadlines.deadline_misses} deadline "
                                   "misses so far")
        self.pub_diag.publish(self._diagnostics(d.status, d.detail, d, u, latency, what))
        throttle = float(self.cfg["warn_throttle"])
        change = self._status_log.update(d.status)     # log transitions only; /diagnostics carries the state
        if change == "warn":      # one call site per severity (rclpy requires it); throttled against flapping
            self.get_logger().warn(status_line(d.status, d.detail), throttle_duration_sec=throttle)
        elif change == "error":
            self.get_logger().error(status_line(d.status, d.detail), throttle_duration_sec=throttle)
        elif change == "recovered":
            self.get_logger().info(f"recovered: {d.detail}", throttle_duration_sec=throttle)
        self.pub_sel.publish(String(data=what["selected_policy"]))
        if d.info is not None:
            sel = int(d.policy) if d.fallback and d.policy is not None else int(d.info.selected)
            t = now_s(self)
            if t < self._last_markers:      # the clock jumped back: restart the rate limit
                self._last_markers = -np.inf
            # Rate-limited, and only built when someone listens (65 quadrotor rollouts: ~15 ms of Python).
            if t - self._last_markers >= float(self.cfg["rollout_marker_period"]) and (
                    self.pub_markers.get_subscription_count() or self.pub_path.get_subscription_count()):
                self._last_markers = t
                pos = self.filter.rollout_positions(d.info)
                stamp = self.get_clock().now().to_msg()
                if np.all(np.isfinite(pos)):
                    frame = self._state_frame
                    markers = conv.rollout_markers(pos, sel, list(self.filter.policy_names), frame, stamp)
                    if self.sensing_range > 0:
                        markers.markers.append(conv.sensing_disk_marker(pos[sel][0], self.sensing_range,
                                                                        frame, stamp))
                    self.pub_markers.publish(markers)
                    self.pub_path.publish(conv.path_from_positions(pos[sel], frame, stamp))

    def _diagnostic_keys(self) -> tuple:
        names = tuple(self.filter.policy_names)
        if getattr(self, "_keys_for", None) != names:
            self._keys_for, self._keys = names, diagnostic_keys(names)
        return self._keys

    def _diagnostics(self, status: Status, detail: str, d, u=None, latency=None, what=None) -> DiagnosticArray:
        """One DiagnosticArray on the node's fixed key set (runtime.diagnostic_keys): a status-timer tick
        (``d`` None) carries the keys of a command answer too, 'n/a' where it has no value."""
        from .. import runtime as rt

        values = {"status_code": int(status), "reason": status.reason,
                  "method": getattr(self.filter, "method", "pl_cbf"), "active": self.active,
                  "mode": self.runtime.mode, "nominal_received": int(getattr(self, "nominal_received", 0)),
                  "nominal_dropped": int(getattr(self, "nominal_dropped", 0)),
                  "messages_unreadable": int(getattr(self, "messages_unreadable", 0)),
                  "clock_jumps": int(self.runtime.clock_jumps)}
        values.update(self.deadlines.totals())
        if self.runtime.last_clock_jump:
            values["last_clock_jump"] = self.runtime.last_clock_jump
        values.update(what or {})       # selected_policy, intervening, ... (runtime.decision_values)
        if d is not None and d.info is not None:
            info = d.info
            values.update({
                "obstacles_dropped": int(d.obstacles_dropped),
                "path_points": int(d.path_points),
                "solve_time_ms": float(d.solve_ms),
                "node_latency_ms": "n/a" if latency is None else float(latency),
                "no_safe_policy": not bool(np.any(info.safe)),
            })
            for name, h, v in zip(self.filter.policy_names, np.asarray(info.H), np.asarray(info.volume)):
                values[f"H.{name}"] = float(h)
                values[f"volume.{name}"] = float(v)
        if u is not None:
            values["cmd"] = [float(v) for v in u]
        if d is not None and d.u_nom is not None:
            values["nominal"] = [float(v) for v in d.u_nom]
        late = "stall_s" in values or values.get("deadline_met") is False
        if "stall_s" in values:
            detail = f"{detail}; STALL: {self.deadlines.stalls[-1].describe()}"
        values = every_key(values, self._diagnostic_keys())
        msg = DiagnosticArray()
        msg.header.stamp = self.get_clock().now().to_msg()
        msg.status = [conv.diagnostic_status(f"{self.get_name()}: {METHOD_TITLES.get(values['method'], values['method'])} safety filter", self.get_fully_qualified_name(),
                                             max(rt.mode_level(self.runtime.mode, status),
                                                 rt.LEVEL_OK if self.active and not late else rt.LEVEL_WARN),
                                             detail, values)]
        return msg
