"""YAML configuration -> validated FilterSpec and FilterParams (plain Python, before any jit).

The filter block is the node's ``ros__parameters`` mapping (see config/*.yaml); the policy
library is a separate YAML file with a ``policies:`` list. Every error names the key.
"""
from __future__ import annotations

import difflib
import os
from pathlib import Path

import numpy as np
import yaml

from .methods.base import QP_BACKENDS, FilterSpec, make_params
from . import methods
from .models import make_model
from .policies import build_library
from .core.rollout import INTEGRATORS

FILTER_KEYS = {
    "method": str, "model": str, "model_params": dict, "library_file": str, "library": list, "horizon": float, "dt": float,
    "integrator": str, "alpha": float, "qp_backend": str, "qp_solver": str, "robot_radius": float,
    "max_obstacles": int, "max_plan": int, "halfplanes": list, "state_lower": list, "state_upper": list,
    "fallback_command": list, "unroll": int, "max_path": int, "library_count": int, "tangent_layout": str, "verify_step": bool, "rollout_output": str, "obstacle_box": list, "gradient": str, "policy_hold": str,
    "barrier_margin": float, "cbf_condition": str, "sensing_range": float, "unseen_obstacle_speed": float,
    "unseen_obstacle_radius": float, "unseen_obstacle_window": float, "uncertified_selection": str,
    "uncertified_hysteresis": float,
}


class ConfigError(ValueError):
    """A configuration error; the message names the offending key."""


def _search_dirs(base_dir):
    dirs = []
    if base_dir is not None:
        dirs.append(Path(base_dir))
    dirs.append(Path.cwd())
    dirs.append(Path.cwd() / "config")
    dirs.append(Path(__file__).resolve().parents[2] / "config")   # source checkout
    try:
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory("plcbf_ros")) / "config")
    except Exception:  # no ament index (plain Python use)
        pass
    import sys

    dirs.append(Path(sys.prefix) / "share" / "plcbf_ros" / "config")
    return dirs


def resolve_path(name: str, base_dir=None, key: str = "library_file") -> Path:
    """Resolve a file name: absolute, else relative to the config file, cwd, or the package share."""
    p = Path(os.path.expanduser(name))
    if p.is_absolute():
        if p.is_file():
            return p
        raise ConfigError(f"{key}: file not found: {p}")
    for d in _search_dirs(base_dir):
        if (d / p).is_file():
            return (d / p).resolve()
    raise ConfigError(f"{key}: file '{name}' not found (looked in {[str(d) for d in _search_dirs(base_dir)]})")


def load_yaml(path, key: str = "file"):
    try:
        with open(path) as fh:
            data = yaml.safe_load(fh)
    except yaml.YAMLError as exc:
        raise ConfigError(f"{key}: malformed YAML in {path}: {exc}") from None
    except OSError as exc:
        raise ConfigError(f"{key}: cannot read {path}: {exc}") from None
    return data


def node_parameters(data, node_name: str, path="config"):
    """The ``node_name: ros__parameters:`` block of a ROS 2 parameters file.

    Keys tried, in order: ``node_name``, ``/node_name``, ``/**/node_name`` (the node in any
    namespace: what the shipped configs use) and ``/**`` (every node).
    """
    if not isinstance(data, dict):
        raise ConfigError(f"{path}: top level must be a mapping '{node_name}: ros__parameters: ...'")
    for key in (node_name, "/" + node_name, "/**/" + node_name, "/**"):
        block = data.get(key)
        if isinstance(block, dict) and isinstance(block.get("ros__parameters"), dict):
            return block["ros__parameters"]
    raise ConfigError(f"{path}: no '{node_name}: ros__parameters:' block")


def load_library_entries(path) -> list:
    data = load_yaml(path, key="library_file")
    if not isinstance(data, dict) or "policies" not in data:
        raise ConfigError(f"library_file: {path} must contain a 'policies:' list")
    return data["policies"]


def _typed(cfg, key, typ, default):
    val = cfg.get(key, default)
    if typ is float:
        if isinstance(val, bool) or not isinstance(val, (int, float)):
            raise ConfigError(f"{key}: must be a number, got {val!r}")
        return float(val)
    if typ is int:
        if isinstance(val, bool) or not isinstance(val, int):
            raise ConfigError(f"{key}: must be an integer, got {val!r}")
        return val
    if not isinstance(val, typ):
        raise ConfigError(f"{key}: must be a {typ.__name__}, got {val!r}")
    return val


def override_count(entries, count: int, key: str = "library") -> list:
    """A copy of the library entries with ``count`` set on every entry that has one (library_count)."""
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ConfigError(f"library_count: must be an integer >= 1 (0: as in the library), got {count!r}")
    if not isinstance(entries, list):
        raise ConfigError(f"{key}: must be a non-empty list of policies")
    out = [dict(e, count=count) if isinstance(e, dict) and "count" in e else e for e in entries]
    if not any(isinstance(e, dict) and "count" in e for e in entries):
        raise ConfigError(f"library_count: the library ({key}) has no entry with a 'count' to override")
    return out


def build_filter(cfg: dict, base_dir=None, extra_keys=()):
    """Validate a filter configuration mapping and build the filter of its ``method`` (default pl_cbf:
    a SafetyFilter; see plcbf_ros.methods).

    Keys: model, model_params, library_file | library, horizon [s], dt [s], integrator, alpha,
    qp_backend, qp_solver, robot_radius, max_obstacles, max_plan, halfplanes (flat list of
    [nx, ny, nz, offset] quadruples), state_lower/state_upper (n values, null for none),
    fallback_command (m values), unroll, and the keys of FILTER_KEYS documented in the README
    (library_count, max_path, tangent_layout, verify_step, rollout_output, obstacle_box, gradient,
    policy_hold, barrier_margin, cbf_condition). Unknown keys are errors unless listed in extra_keys.
    """
    if not isinstance(cfg, dict):
        raise ConfigError("filter configuration must be a mapping")
    method = _typed(cfg, "method", str, "pl_cbf")
    if method not in methods.METHODS:
        raise ConfigError(f"method: unknown '{method}' (known: {sorted(methods.METHODS)})")
    known = set(FILTER_KEYS) | methods.all_method_keys() | set(extra_keys)
    unknown = set(cfg) - known
    if unknown:
        key = sorted(unknown)[0]
        near = difflib.get_close_matches(key, sorted(known | NODE_ONLY_KEYS), n=1, cutoff=0.75)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise ConfigError(f"{key}: unknown parameter{hint} (filter parameters: {sorted(FILTER_KEYS)}; method "
                          f"parameters: {sorted(methods.all_method_keys())}; node parameters: {sorted(extra_keys)})")
    own = methods.method_keys(method)
    for key in sorted(set(cfg) & (methods.all_method_keys() | set(methods.PL_CBF_ONLY_KEYS))):
        if key in own or (key in methods.PL_CBF_ONLY_KEYS and (method in ("pl_cbf", "pcbf")
                                                               or cfg[key] == methods.PL_CBF_ONLY_KEYS[key])):
            continue      # a PL-CBF-only key at its default (-p verify_step:=false) is harmless
        raise ConfigError(f"{key}: does not apply to method '{method}' (its own keys: {sorted(own) or 'none'})")
    options = {methods.short_name(method, key): _typed(cfg, key, typ, default)
               for key, (typ, default, _) in methods.METHOD_OPTIONS[method].items()}
    if "model" not in cfg:
        raise ConfigError("model: missing")
    try:
        model = make_model(_typed(cfg, "model", str, None), **_typed(cfg, "model_params", dict, {}))
    except ConfigError:
        raise
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    dt = _typed(cfg, "dt", float, 0.05)
    horizon = _typed(cfg, "horizon", float, 2.0)
    if not dt > 0:
        raise ConfigError(f"dt: must be > 0, got {dt}")
    if not horizon >= dt:
        raise ConfigError(f"horizon: must be >= dt ({dt}), got {horizon}")
    integrator = _typed(cfg, "integrator", str, "rk4")
    if integrator not in INTEGRATORS:
        raise ConfigError(f"integrator: unknown '{integrator}' (known: {list(INTEGRATORS)})")
    backend = _typed(cfg, "qp_backend", str, "closed_form")
    if backend not in QP_BACKENDS:
        raise ConfigError(f"qp_backend: unknown '{backend}' (known: {list(QP_BACKENDS)})")
    alpha = _typed(cfg, "alpha", float, 1.0)
    if not alpha > 0:
        raise ConfigError(f"alpha: must be > 0, got {alpha}")
    if "library" in cfg:
        entries, key = cfg["library"], "library"
    elif "library_file" in cfg:
        lib_path = resolve_path(_typed(cfg, "library_file", str, None), base_dir)
        entries, key = load_library_entries(lib_path), f"library_file({lib_path.name}).policies"
    else:
        raise ConfigError("library_file: missing (or give 'library' inline)")
    if _typed(cfg, "unroll", int, 1) < 1:
        raise ConfigError(f"unroll: must be an integer >= 1 (lax.scan unroll factor), got {cfg['unroll']!r}")
    count = _typed(cfg, "library_count", int, 0)
    if count:
        entries = override_count(entries, count, key)
    entries = _method_entries(method, cfg, entries, key)
    try:
        library = build_library(entries, model, default_alpha=alpha, key=key)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    hp = _typed(cfg, "halfplanes", list, [])
    if len(hp) % 4:
        raise ConfigError(f"halfplanes: flat list of [nx, ny, nz, offset] quadruples, got {len(hp)} numbers")

    def bounds(key):
        raw = cfg.get(key)
        if raw is None:
            return None
        if not isinstance(raw, list) or len(raw) != model.n:
            raise ConfigError(f"{key}: must list {model.n} values (null for none) in order {list(model.state_names)}")
        default = -np.inf if key == "state_lower" else np.inf
        return [default if v is None else float(v) for v in raw]

    fallback = cfg.get("fallback_command")
    if fallback is not None and (not isinstance(fallback, list) or len(fallback) != model.m):
        raise ConfigError(f"fallback_command: must list {model.m} values in order {list(model.input_names)}")
    try:
        params = make_params(model, library, robot_radius=_typed(cfg, "robot_radius", float, 0.0),
                             halfplanes=np.asarray(hp, float).reshape(-1, 4) if hp else None,
                             state_lower=bounds("state_lower"), state_upper=bounds("state_upper"),
                             fallback_u=fallback, barrier_margin=_typed(cfg, "barrier_margin", float, 0.0),
                             obstacle_box=cfg.get("obstacle_box"),
                             sensing_range=_typed(cfg, "sensing_range", float, 0.0),
                             unseen_obstacle_speed=_typed(cfg, "unseen_obstacle_speed", float, 0.0),
                             unseen_obstacle_radius=_typed(cfg, "unseen_obstacle_radius", float, 0.0),
                             unseen_obstacle_window=_window(cfg),
                             uncertified_hysteresis=_typed(cfg, "uncertified_hysteresis", float, 0.0))
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    spec = FilterSpec(model=model, library=library, horizon_steps=int(round(horizon / dt)), dt=dt,
                      integrator=integrator, max_obstacles=_typed(cfg, "max_obstacles", int, 8),
                      max_plan=_typed(cfg, "max_plan", int, 1), max_path=_typed(cfg, "max_path", int, 1),
                      unroll=_typed(cfg, "unroll", int, 1),
                      qp_backend=backend, qp_solver=_typed(cfg, "qp_solver", str, "osqp"),
                      gradient=_typed(cfg, "gradient", str, "lie"),
                      policy_hold=_typed(cfg, "policy_hold", str, "zoh"),
                      cbf_condition=_typed(cfg, "cbf_condition", str, "continuous"),
                      tangent_layout=_typed(cfg, "tangent_layout", str, "auto"),
                      verify_step=_typed(cfg, "verify_step", bool, False),
                      rollout_output=_typed(cfg, "rollout_output", str, "states"),
                      uncertified_selection=_typed(cfg, "uncertified_selection", str, "largest_h"))
    try:
        return methods.build(method, spec, params, options)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _window(cfg) -> float:
    """unseen_obstacle_window [s]: 0 (the default) means the whole horizon (inf)."""
    w = _typed(cfg, "unseen_obstacle_window", float, 0.0)
    if w < 0:
        raise ConfigError(f"unseen_obstacle_window: must be >= 0 s (0: the whole horizon), got {w}")
    return np.inf if w == 0 else w


def _method_entries(method: str, cfg: dict, entries, key: str) -> list:
    """The library entries a method uses: all of them, or the named backup (and nominal) policies."""
    use = methods.POLICY_USE[method]
    if use == "library":
        return entries
    if not isinstance(entries, list):
        raise ConfigError(f"{key}: must be a non-empty list of policies")
    names = [e.get("name") for e in entries if isinstance(e, dict)]
    wanted = [("backup_policy", _typed(cfg, "backup_policy", str, ""))]
    if use == "backup+nominal":
        wanted.append(("nominal_policy", _typed(cfg, "nominal_policy", str, "nominal")))
    out = []
    for k, name in wanted:
        if not name:
            raise ConfigError(f"{k}: method '{method}' needs the name of a policy of {key} (one of {names})")
        if name not in names:
            raise ConfigError(f"{k}: no policy named '{name}' in {key} (policies: {names})")
        entry = dict(entries[names.index(name)])
        if "count" in entry:
            raise ConfigError(f"{k}: policy '{name}' is a family ('count'); name a single policy")
        out.append(entry)
    if len(out) == 2 and out[0]["name"] == out[1]["name"]:
        raise ConfigError(f"nominal_policy: must differ from backup_policy ('{out[0]['name']}')")
    return out


def load_filter(path, node_name: str = "safety_filter", overrides=None):
    """Build a filter (any method) from a ROS 2 parameters file (its ``safety_filter: ros__parameters``
    block). ``overrides`` replace keys; an override of None removes the key."""
    path = Path(path)
    params = dict(node_parameters(load_yaml(path, key=str(path)), node_name, str(path)))
    for k, v in (overrides or {}).items():
        if v is None:
            params.pop(k, None)
        else:
            params[k] = v
    return build_filter(params, base_dir=path.parent, extra_keys=NODE_ONLY_KEYS)


# Parameters that belong to the ROS node (topics, QoS, timeouts), ignored by the core (sensing_range is
# both: the node draws the sensing disk, the core's FILTER_KEYS read it for the sensing frontier).
NODE_ONLY_KEYS = {
    "state_topic", "obstacles_topic", "friction_topic", "nominal_topic", "plan_topic", "path_topic", "cmd_topic",
    "state_qos", "obstacles_qos", "friction_qos", "nominal_qos", "state_timeout", "obstacles_timeout",
    "friction_timeout", "nominal_timeout", "fallback_mode", "rollout_marker_period", "status_period",
    "frame_id", "use_sim_time", "warn_throttle", "filter", "executor", "realtime_priority", "config_dir",
    "mode", "predict_state_to_now", "obstacles_durability", "lifecycle",
    "position_max", "speed_max", "obstacle_radius_max", "obstacle_speed_max", "friction_min", "friction_max",
    "sensing_range", "overload_policy", "clock_jump_threshold",
}
