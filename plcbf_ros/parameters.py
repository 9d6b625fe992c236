"""The safety_filter's parameters: one table (SCHEMA) of name, type, default, range or choices, whether it
can change while the node runs, the methods it applies to and its description.

The table drives everything that knows a parameter:
  * config.build_filter checks each filter and method key with ``check`` (one validation per key; what
    spans several keys, such as horizon >= dt or the library, stays in config.py);
  * the node (nodes/safety_filter_body.py) declares every parameter with its default and a
    ParameterDescriptor (nodes/common.py ``descriptor``), validates node keys and live changes with
    ``check`` and accepts an integer where a double is expected, as a parameters file does;
  * docs/node.md's parameter table is ``markdown_table()``
    (``python -m plcbf_ros.parameters --markdown``; a test compares the two).

Adding a parameter: one ``Param(...)`` line in ``_FILTER``, ``_NODE`` (or METHOD_OPTIONS in methods/ for a
method's own key), then ``python -m plcbf_ros.parameters --write-docs``; the code reads it with
``cfg[name]`` (node) or from the validated values in config.build_filter.
ROS-free on purpose: the offline tools (replay, experiments) use it without rclpy.
"""
from __future__ import annotations

import argparse
import math
import re
import sys
from dataclasses import dataclass
from pathlib import Path

from . import methods
from .core.rollout import INTEGRATORS
from .methods.base import (CBF_CONDITIONS, GRADIENT_MODES, POLICY_HOLDS, QP_BACKENDS, ROLLOUT_OUTPUTS,
                           ROLLOUT_PRECISIONS, TANGENT_LAYOUTS, UNCERTIFIED_SELECTIONS)
from .models import MODELS

# Choices of node parameters (the node layer imports them from here; runtime.py keeps its own MODES and
# FALLBACK_MODES, equal to these: test/test_parameters.py checks it).
QOS_NAMES = ("reliable", "best_effort")
DURABILITY_NAMES = ("volatile", "transient_local")
EXECUTORS = ("lean", "single")
OVERLOAD_POLICIES = ("newest", "every")
MODES = ("filter", "shadow", "pass_through")
FALLBACK_MODES = ("safest_policy", "command")
STALE_STATE_RULES = ("predict", "last_state")

INPUTS = ("state", "obstacles", "friction", "nominal")
DOCS_BEGIN, DOCS_END = "<!-- parameters:begin -->", "<!-- parameters:end -->"


class ConfigError(ValueError):
    """A configuration error; the message names the offending key."""


@dataclass(frozen=True)
class Param:
    """One parameter. ``kind``: 'filter' (the filter block), 'method' (a method's own key) or 'node'.

    ``default`` None: no default (required, or absent = not used). ``low``/``high``: inclusive bounds,
    ``low_open``: the lower bound excluded (> low). ``live``: may change while the node runs (values
    swapped into the compiled step, or node settings); the others are read-only on the plain node.
    ``methods``: the methods it applies to (empty: all); a value other than the default given to another
    method is an error. ``declared``: 'node' (declared by the node), 'dotted' (a mapping, declared as
    ``name.<key>`` from the parameters file), 'rclpy' (declared by rclpy itself) or 'python' (no ROS form).
    ``items``: element type of a list; ``items_none``: null elements allowed.
    """
    name: str
    type: type
    default: object
    kind: str
    description: str
    live: bool = False
    low: float | None = None
    high: float | None = None
    low_open: bool = False
    choices: tuple = ()
    methods: tuple = ()
    nonempty: bool = False
    items: type | None = None
    items_none: bool = False
    declared: str = "node"
    unit: str = ""

    @property
    def has_range(self) -> bool:
        return self.low is not None or self.high is not None


def _p(name, typ, default, description, **kw):
    return Param(name, typ, default, "filter", description, **kw)


def _n(name, typ, default, description, **kw):
    return Param(name, typ, default, "node", description, **kw)


def _md(text):
    return text.replace("|", "\\|")


SINGLE_FALLBACK = tuple(m for m, use in methods.POLICY_USE.items() if use != "library")
PL_CBF_OWN = ("pl_cbf", "pcbf")

_FILTER = [
    _p("method", str, "pl_cbf", "the safety filter ([methods.md](methods.md))", choices=tuple(methods.METHODS)),
    _p("model", str, None, "the robot model (required)", choices=tuple(MODELS)),
    _p("model_params", dict, {}, "the model's parameters (e.g. `{a_max: 0.5}`, `{v0: 2.0}`); on the node "
       "`model_params.<name>`", declared="dotted"),
    _p("library_file", str, None, "policy library YAML (required, or `library`); a relative name is looked up in "
       "`config_dir` first, then the working directory, its `config/`, the source checkout's `config/` and the "
       "package share"),
    _p("library", list, None, "the library inline (a `policies:` list) instead of `library_file`; Python API "
       "only (a ROS parameter cannot hold a list of mappings)", declared="python"),
    _p("library_count", int, 0, "overrides `count` of every library entry that has one (e.g. "
       "`-p library_count:=16` with `quadrotor_library.yaml` for 16 headings); 0 = as in the file", low=0),
    _p("horizon", float, 2.0, "rollout horizon; >= `dt`", low=0.0, low_open=True, unit="s"),
    _p("dt", float, 0.05, "rollout step and control period; the sampled condition takes it as the time each "
       "command is held", low=0.0, low_open=True, unit="s"),
    _p("integrator", str, "rk4", "`exact`: zero-order-hold matrix exponential, linear models only",
       choices=INTEGRATORS),
    _p("policy_hold", str, "zoh", "`zoh`: policies sampled once per step and held, as the robot holds "
       "commands; `continuous`", choices=POLICY_HOLDS),
    _p("alpha", float, 1.0, "class-K gain alpha(H) = alpha H (global; a per-policy `alpha` in the library "
       "overrides it)", live=True, low=0.0, low_open=True),
    _p("cbf_condition", str, "continuous", "`sampled` (all shipped configs): eq. 11 over one held control "
       "period, needs alpha dt <= 1 and `gradient: lie`; `continuous`: the paper's continuous-time condition "
       "([methods.md](methods.md#what-the-filter-computes-and-where-it-differs-from-the-research-code))",
       choices=CBF_CONDITIONS),
    _p("gradient", str, "lie", "`lie`: only g^T grad H and grad H . f + dH/dt; `forward` / `reverse`: the full "
       "gradient, in `FilterInfo.grad_H` of the Python API, continuous condition only", choices=GRADIENT_MODES),
    _p("qp_backend", str, "closed_form", "the CBF-QP solver (`qpsolvers`: with `qp_solver`)", choices=QP_BACKENDS),
    _p("qp_solver", str, "osqp", "the `qpsolvers` solver", nonempty=True),
    _p("robot_radius", float, 0.0, "added to every obstacle radius and half-plane offset", live=True, low=0.0,
       unit="m"),
    _p("max_obstacles", int, 8, "obstacle slots (padding); the nearest are kept", low=1),
    _p("max_plan", int, 1, "rows of `nominal_plan` kept", low=1),
    _p("max_path", int, 1, "waypoints of `nominal_path` kept", low=1),
    _p("unroll", int, 1, "`lax.scan` unroll factor of the rollouts: a compile-time speed knob with no effect "
       "on the values (`bench/filter_step.py --unroll N` measures it, see [benchmarks.md](benchmarks.md))", low=1),
    _p("verify_step", bool, False, "sampled condition only: the QP's input is checked by an exact rollout of "
       "the selected policy and backtracked toward the policy's own input where it fails (closed-form QP only)",
       methods=PL_CBF_OWN),
    _p("tangent_layout", str, "auto", "how the sampled condition's input derivatives are computed, the same "
       "values; `auto` = `forward` (sensitivities carried forward, h evaluated after the rollout scan)",
       choices=TANGENT_LAYOUTS, methods=PL_CBF_OWN),
    _p("rollout_precision", str, "float64", "arithmetic of the sampled condition's rollouts (`tangent_layout` "
       "`forward`): `float32` (in a frame centred on the robot for the quadrotor) makes the step "
       "1.1-1.4x faster from 65 policies on and moves H_T and H_next by float32 rounding (~1e-5 m over the quadrotor's "
       "horizon) and, where two rollout samples nearly tie for the minimum, the input derivative to the "
       "other sample's; the QP, the secant check and `verify_step` stay float64",
       choices=ROLLOUT_PRECISIONS, methods=PL_CBF_OWN),
    _p("policy_chunk", int, 32, "sampled condition, `tangent_layout` `forward`: a policy type with more policies is "
       "rolled out this many at a time, one chunk after another (the same values; a smaller working set per "
       "scan step); 0 = all at once", low=0, methods=PL_CBF_OWN),
    _p("obstacle_box", list, None, "`[x_lo, x_hi, y_lo, y_hi]` [m]: walls the predicted obstacles bounce off, one "
       "mirror reflection each; an obstacle reported just outside a wall is mirrored too, at most ~2 v dt off; "
       "none: no walls", items=float),
    _p("rollout_output", str, "states", "what `FilterInfo.rollouts` holds; `SafetyFilter.rollout_positions` "
       "reads either", choices=ROLLOUT_OUTPUTS),
    _p("halfplanes", list, [], "flat `[nx, ny, nz, offset]` quadruples: n . p >= offset + robot_radius",
       items=float),
    _p("state_lower", list, None, "n values in state order, `null` for none (none: unbounded)", items=float,
       items_none=True),
    _p("state_upper", list, None, "n values in state order, `null` for none (none: unbounded)", items=float,
       items_none=True),
    _p("barrier_margin", float, 0.0, "the QP keeps H >= this (certification is still H > 0)", live=True, low=0.0),
    _p("moving_obstacle_margin", float, 0.0, "added to the radius of every moving obstacle (a row with a non-zero "
       "velocity) in certification and the QP alike; rows at rest (a map's pillars) keep theirs, so "
       "`robot_radius` can stay small against what is known exactly "
       "([methods.md](methods.md#a-margin-for-moving-obstacles-moving_obstacle_margin)); pl_cbf / pcbf",
       low=0.0, unit="m"),
    _p("sensing_range", float, 0.0, "your sensor's range (surface distance), 0 = none (every obstacle is in the "
       "snapshot). The filter keeps every rollout clear of what may lie beyond it over its first "
       "`unseen_obstacle_window` ([methods.md](methods.md#limited-sensing-the-sensing-frontier-sensing_range)); the "
       "node also draws the sensing disk in `~/rollouts`", low=0.0, unit="m"),
    _p("unseen_obstacle_speed", float, 0.0, "the fastest an obstacle outside `sensing_range` may move (sensing "
       "frontier)", low=0.0, unit="m/s"),
    _p("unseen_obstacle_radius", float, 0.0, "0 for a sensor that reports surfaces within `sensing_range`; the "
       "largest obstacle radius for one that measures centre distance", low=0.0, unit="m"),
    _p("unseen_obstacle_window", float, 0.0, "rollout time the sensing frontier covers (0: the whole horizon)",
       low=0.0, unit="s"),
    _p("position_error_bound", float, 0.0, "robust margin: how far the robot's rollout positions may be from the "
       "true ones (position estimate error, plus what the state estimate's error does over the horizon, e.g. "
       "+ velocity error / kp_v for a velocity loop); lowers every obstacle and half-plane term "
       "([methods.md](methods.md#imperfect-perception-the-robust-margin)); 0 = exact state", low=0.0, unit="m"),
    _p("obstacle_position_error_bound", float, 0.0, "robust margin: the largest error of a reported obstacle "
       "position; lowers every obstacle term", low=0.0, unit="m"),
    _p("obstacle_velocity_error_bound", float, 0.0, "robust margin: the largest error of a reported obstacle "
       "velocity; lowers every obstacle term by this times the prediction time", low=0.0, unit="m/s"),
    _p("map_obstacles_exact", bool, False, "robust margin: obstacle rows with zero velocity come from a map and "
       "are exact, so the two obstacle error bounds lower only the rows with a velocity (tracked obstacles); "
       "the position error bound still lowers every term"),
    _p("friction_error_bound", float, 0.0, "robust margin: how much the friction estimate may exceed the true "
       "friction (bias, and the change of surface during its delay); the rollouts use max(mu - this, "
       "`friction_floor`); 0 = the estimate as given", live=True, low=0.0),
    _p("friction_floor", float, 0.05, "the lowest friction the robot can meet: the friction margin never assumes "
       "less", live=True, low=0.0, low_open=True),
    _p("uncertified_selection", str, "largest_h", "with no certified policy: `largest_h` (the paper) or "
       "`latest_violation` (latest first violation, ties by H_T) or `held_largest_h` (the largest H_T, "
       "the previous choice held within `uncertified_h_hysteresis`; "
       "[methods.md](methods.md#when-nothing-is-certified-uncertified_selection)); used by pl_cbf / pcbf",
       choices=UNCERTIFIED_SELECTIONS),
    _p("uncertified_hysteresis", float, 0.0, "`latest_violation` keeps the previous choice unless another "
       "violates at least this much later", low=0.0, unit="s"),
    _p("uncertified_h_hysteresis", float, 0.0, "`held_largest_h` keeps the previous choice unless another "
       "policy's H_T is larger by at least this much", low=0.0, unit="m"),
    _p("fallback_command", list, None, "m values in input order: the fixed fallback of `fallback_mode: "
       "command` (none: zeros)", items=float),
    Param("backup_policy", str, "", "method", "the library policy a single-fallback method uses (required "
          "there)", methods=SINGLE_FALLBACK),
    Param("nominal_policy", str, "nominal", "method", "the policy that predicts the planner",
          methods=tuple(m for m, use in methods.POLICY_USE.items() if use == "backup+nominal"), nonempty=True),
]

# A method's own keys come from its table (methods/__init__.py METHOD_OPTIONS); their bounds from here.
_METHOD_BOUNDS = {"gatekeeper_switch_steps": {"low": 1}, "gatekeeper_candidates": {"low": 1},
                  "backup_cbf_stride": {"low": 1}, "mi_mpc_stride": {"low": 1},
                  "mi_mpc_time_limit": {"low": 0.0, "low_open": True}}
_METHOD = [Param(key, typ, default, "method", text, methods=(method,), **_METHOD_BOUNDS.get(key, {}))
           for method, options in methods.METHOD_OPTIONS.items() for key, (typ, default, text) in options.items()]

_TOPICS = {"state": "state", "obstacles": "obstacles", "friction": "friction", "nominal": "nominal_cmd",
           "plan": "nominal_plan", "path": "nominal_path", "cmd": "cmd"}
_TIMEOUTS = {"state": (0.5, "0 disables"), "obstacles": (0.0, "0 disables"), "friction": (0.0, "0 disables"),
             "nominal": (0.5, "after it the status timer publishes the fallback; 0 disables")}
_NODE = [
    *[_n(f"{k}_topic", str, v, f"topic name of `{v}`", nonempty=True) for k, v in _TOPICS.items()],
    *[_n(f"{k}_qos", str, "reliable", f"reliability of the `{k}` subscription (`best_effort` for SensorDataQoS "
         "publishers)", choices=QOS_NAMES) for k in INPUTS],
    *[_n(f"{k}_timeout", float, d, f"node-clock age after which the last `{k}` is stale; {note}", live=True, low=0.0,
         unit="s") for k, (d, note) in _TIMEOUTS.items()],
    _n("obstacles_durability", str, "volatile", "`transient_local` for a map published once (needs "
       "`obstacles_qos: reliable`; [interface](#interface))", choices=DURABILITY_NAMES),
    _n("config_dir", str, "", "a folder, absolute or relative to the working directory, where relative file "
       "parameters such as `library_file` are looked up first. rclpy does not tell a node which params file it "
       "was given, so a `cfg/params.yaml` beside `cfg/my_lib.yaml` needs `-p config_dir:=cfg` (or `config_dir:` "
       "in the file); `plcbf-launch` passes the folder of its `--params` file unless the file sets one"),
    _n("fallback_mode", str, "safest_policy", "what is published when the filter cannot certify "
       "([fault behaviour](#fault-behaviour-the-contract))", choices=FALLBACK_MODES),
    _n("mode", str, "filter", "[run-time controls](#run-time-controls-modes-enable-live-parameters-state-age)",
       live=True, choices=MODES),
    _n("predict_state_to_now", bool, False, "advance the state by its header age before filtering"),
    _n("overload_policy", str, "newest", "nominal commands arriving faster than the filter answers: `newest` "
       "answers only the newest queued one, `every` each in order ([overload](#overload-and-clock-faults))",
       choices=OVERLOAD_POLICIES),
    _n("clock_jump_threshold", float, 1.0, "with `use_sim_time`, node time advancing more than this between two "
       "callbacks is a forward clock jump; must exceed `status_period`; 0 = forward jumps not detected",
       live=True, low=0.0, unit="s"),
    _n("position_max", float, 1.0e4, "plausibility bound of the state's position (0 disables)", low=0.0,
       unit="m"),
    _n("speed_max", float, 200.0, "plausibility bound of the norm of the model's velocity states (0 disables)",
       low=0.0, unit="m/s"),
    _n("obstacle_radius_max", float, 100.0, "plausibility bound of an obstacle radius (0 disables)", low=0.0,
       unit="m"),
    _n("obstacle_speed_max", float, 200.0, "plausibility bound of an obstacle speed (0 disables)", low=0.0,
       unit="m/s"),
    _n("friction_min", float, 0.01, "plausible friction estimates from this (0 disables the bound)", low=0.0),
    _n("friction_max", float, 3.0, "plausible friction estimates up to this (0 disables the bound)", low=0.0),
    _n("rollout_marker_period", float, 0.2, "time between `~/rollouts` marker arrays", live=True, low=0.0,
       low_open=True, unit="s"),
    _n("status_period", float, 0.5, "time between status-timer diagnostics", low=0.0, low_open=True, unit="s"),
    _n("frame_id", str, "map", "marker frame when the state message names none", nonempty=True),
    _n("warn_throttle", float, 2.0, "throttle of repeated input-error log messages", live=True, low=0.0,
       low_open=True, unit="s"),
    _n("control_period", float, 0.05, "the deadline of an answer, counted from when its nominal command was sent "
       "(the nominal's period; `plcbf-launch` passes the scenario's); late answers are counted in /diagnostics "
       "([real-time contract](#the-real-time-contract))", low=0.0, low_open=True, unit="s"),
    _n("stall_periods", float, 5.0, "no command for more than this many control periods is a stall, a named event "
       "in /diagnostics and the launcher summary", low=1.0),
    _n("stale_state_rule", str, "predict", "what the safest-policy fallback evaluates: `predict` the last good state "
       "advanced through the commands sent since (the model's safe action once that spans more than the horizon), "
       "`last_state` the state as received", choices=STALE_STATE_RULES),
    _n("robot_cmd_timeout", float, 0.0, "the robot's own command timeout: the `predict` rule holds each published "
       "command at most this long, then the model's safe action, as such a robot does (0: the robot holds the last "
       "command; `plcbf-launch` passes its simulator's)", low=0.0, unit="s"),
    _n("executor", str, "lean", "`lean`: our single-thread spin loop (`plcbf_ros/nodes/lean_spin.py`); "
       "`single`: rclpy's SingleThreadedExecutor", choices=EXECUTORS),
    _n("realtime_priority", int, 0, "0 = normal scheduling; 1..99 = SCHED_FIFO for the node's threads, as "
       "ros2_control's controller manager does; needs CAP_SYS_NICE or an rtprio limit, otherwise a warning and "
       "normal scheduling", low=0, high=99),
    _n("lifecycle", bool, False, "true = a managed node ([below](#managed-node-lifecycle-true))"),
    _n("use_sim_time", bool, False, "ROS time from `/clock`; nothing is published before the first `/clock`",
       declared="rclpy"),
]

SCHEMA: dict = {}
for _entry in _FILTER + _METHOD + _NODE:
    if _entry.name in SCHEMA:
        raise RuntimeError(f"parameter '{_entry.name}' is in the schema twice")
    SCHEMA[_entry.name] = _entry

# ROS parameters that rclpy declares on every node and that are no filter setting.
RCLPY_OWN = ("use_sim_time", "start_type_description_service")


def names(kind: str | None = None, declared: str | None = None, live: bool | None = None) -> tuple:
    """Parameter names in table order, optionally of one kind, declaration and liveness."""
    return tuple(p.name for p in SCHEMA.values() if (kind is None or p.kind == kind)
                 and (declared is None or p.declared == declared) and (live is None or p.live == live))


def filter_keys() -> dict:
    """{name: type} of the common filter block (kind 'filter')."""
    return {n: SCHEMA[n].type for n in names("filter")}


def method_keys(method: str) -> set:
    """Keys only some methods take that ``method`` takes (kind 'method' and PL-CBF's own filter keys)."""
    return {p.name for p in SCHEMA.values() if p.methods and method in p.methods}


# ------------------------------------------------------------------------------------------ validation
def _bound_text(p: Param) -> str:
    """'> 0', '>= 1', 'in 0..99' (integers), 'in [a, b]'."""
    low, high = (None if b is None else f"{b:g}" for b in (p.low, p.high))
    if low is not None and high is not None:
        return f"in {low}..{high}" if p.type is int else f"in [{low}, {high}]"
    if low is not None:
        return f"{'>' if p.low_open else '>='} {low}"
    return f"<= {high}"


def _number(p: Param, value):
    """The value of a float or int parameter (an integer is accepted for a float, as YAML writes 1 for 1.0)."""
    if isinstance(value, bool) or not isinstance(value, (int, float)) or (p.type is int and not isinstance(value, int)):
        what = "an integer" if p.type is int else "a number"
        raise ConfigError(f"{p.name}: must be {what}{' ' + _bound_text(p) if p.has_range else ''}, got {value!r}")
    if p.type is float:
        value = float(value)
        if not math.isfinite(value):
            raise ConfigError(f"{p.name}: must be a finite number, got {value!r}")
    low_ok = p.low is None or (value > p.low if p.low_open else value >= p.low)
    if not low_ok or (p.high is not None and value > p.high):
        what = "an integer " if p.type is int else ""
        raise ConfigError(f"{p.name}: must be {what}{_bound_text(p)}, got {value!r}")
    return value


def _item(p: Param, v):
    """A list element of a float list: a number, or a string YAML 1.1 leaves unparsed (PyYAML reads
    ``-1.0e9``, without the exponent's sign, as a string; ROS reads it as the double), or None where allowed."""
    if v is None and p.items_none:
        return None
    if isinstance(v, bool) or not isinstance(v, (int, float, str)):
        raise TypeError(v)
    return float(v)


def check(name: str, value):
    """The validated value of parameter ``name`` (ints become floats for float parameters); ConfigError
    naming the parameter otherwise. None is accepted for a parameter whose default is None."""
    p = SCHEMA[name]
    if value is None and p.default is None:
        return None
    if p.type in (int, float):
        return _number(p, value)
    if p.type is bool:
        if not isinstance(value, bool):
            raise ConfigError(f"{name}: must be true or false, got {value!r}")
        return value
    if p.type is str:
        if not isinstance(value, str):
            raise ConfigError(f"{name}: must be a string, got {value!r}")
        if p.choices and value not in p.choices:
            raise ConfigError(f"{name}: unknown '{value}' (known: {list(p.choices)})")
        if p.nonempty and not value:
            raise ConfigError(f"{name}: must be a non-empty name, got {value!r}")
        return value
    if p.type is dict:
        if not isinstance(value, dict):
            raise ConfigError(f"{name}: must be a mapping, got {value!r}")
        return value
    if p.type is list:
        if isinstance(value, tuple):
            value = list(value)
        if not isinstance(value, list):
            raise ConfigError(f"{name}: must be a list, got {value!r}")
        if p.items is float:
            try:
                value = [_item(p, v) for v in value]
            except (TypeError, ValueError):
                raise ConfigError(f"{name}: must be a list of numbers{' (null for none)' if p.items_none else ''}, "
                                  f"got {value!r}") from None
        return value
    raise RuntimeError(f"{name}: no check for type {p.type}")       # a schema entry of an unknown type


def value(cfg: dict, name: str):
    """The validated value of ``name`` in a configuration mapping, its default when absent."""
    return check(name, cfg[name]) if name in cfg else SCHEMA[name].default


# ------------------------------------------------------------------------------------------ the docs table
def _code(v) -> str:
    if v is None:
        return ""
    if isinstance(v, bool):
        return f"`{str(v).lower()}`"
    if isinstance(v, str):
        return f"`{v}`" if v else "`''`"
    if isinstance(v, float) and abs(v) >= 1e4:
        return f"`{v:g}`"
    return f"`{v}`"


def _default_text(p: Param) -> str:
    if p.default is None:
        return "(required)" if p.name in ("model", "library_file") else "none"
    if p.type is dict and not p.default:
        return "`{}`"
    return _code(p.default)


def _values_text(p: Param) -> str:
    if p.choices:
        return " \\| ".join(f"`{c}`" for c in p.choices)
    return _bound_text(p) if p.has_range else ""


def _kind_text(p: Param) -> str:
    if p.methods:
        return f"{p.kind}: " + ", ".join(f"`{m}`" for m in p.methods)
    return p.kind


def _live_text(p: Param) -> str:
    if p.declared == "python":
        return ""
    return "live" if p.live else "start-up"


def markdown_table() -> str:
    """docs/node.md's parameter table, from SCHEMA (one row per parameter, table order)."""
    rows = ["| parameter | kind | type | default | values | changes | meaning |", "|---|---|---|---|---|---|---|"]
    for p in SCHEMA.values():
        unit = f" {p.unit}" if p.unit and p.default is not None else ""
        rows.append(f"| `{p.name}` | {_kind_text(p)} | {p.type.__name__} | {_default_text(p)}{unit} | "
                    f"{_values_text(p)} | {_live_text(p)} | {_md(p.description)} |")
    return "\n".join(rows) + "\n"


DOCS = Path(__file__).resolve().parents[1] / "docs" / "node.md"


def docs_table(text: str) -> str:
    """The text between the parameters markers of docs/node.md."""
    m = re.search(re.escape(DOCS_BEGIN) + r"\n(.*?)" + re.escape(DOCS_END), text, re.S)
    if m is None:
        raise ValueError(f"no '{DOCS_BEGIN}' ... '{DOCS_END}' block")
    return m.group(1)


def with_table(text: str) -> str:
    """``text`` (docs/node.md) with the generated table between its markers."""
    old = docs_table(text)
    return text.replace(DOCS_BEGIN + "\n" + old + DOCS_END, DOCS_BEGIN + "\n" + markdown_table() + DOCS_END)


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m plcbf_ros.parameters",
                                 description="The safety_filter's parameter table (docs/node.md).")
    ap.add_argument("--markdown", action="store_true", help="print the markdown table")
    ap.add_argument("--write-docs", action="store_true", help=f"write the table into {DOCS}")
    args = ap.parse_args(argv)
    if args.write_docs:
        DOCS.write_text(with_table(DOCS.read_text()))
        print(f"wrote {len(SCHEMA)} parameters into {DOCS}")
    if args.markdown or not args.write_docs:
        sys.stdout.write(markdown_table())
    return 0


if __name__ == "__main__":
    sys.exit(main())
