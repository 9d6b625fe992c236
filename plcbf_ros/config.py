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

from . import methods, parameters
from .methods.base import FilterSpec, make_params
from .models import make_model
from .parameters import ConfigError
from .policies import build_library

# The key tables, views of the one parameter table (parameters.SCHEMA): filter keys {name: type}, and the
# node's own keys (topics, QoS, timeouts, ...), which the core ignores.
FILTER_KEYS = parameters.filter_keys()
NODE_ONLY_KEYS = frozenset(parameters.names("node"))


# Where the shipped configs (config/*.yaml) are, besides the folders a caller names: the source checkout
# (this file's package's parent), then an install's share/plcbf_ros/config: the ament index (colcon),
# sys.prefix (a venv or system pip install), the user base (pip --user). setup.py installs them there.
CHECKOUT_CONFIG = Path(__file__).resolve().parents[1] / "config"


def shipped_config_dirs() -> list:
    """The folders that may hold the shipped configs, in the order tried (existing or not)."""
    import site
    import sys

    dirs = [CHECKOUT_CONFIG]
    try:
        from ament_index_python.packages import get_package_share_directory

        dirs.append(Path(get_package_share_directory("plcbf_ros")) / "config")
    except Exception:  # no ament index (plain Python use)
        pass
    dirs.append(Path(sys.prefix) / "share" / "plcbf_ros" / "config")
    user_base = getattr(site, "USER_BASE", None)
    if user_base:
        dirs.append(Path(user_base) / "share" / "plcbf_ros" / "config")
    out = []
    for d in dirs:
        if d not in out:
            out.append(d)
    return out


def _search_dirs(base_dir):
    dirs = []
    if base_dir is not None:
        dirs.append(Path(base_dir))
    dirs.append(Path.cwd())
    dirs.append(Path.cwd() / "config")
    return dirs + shipped_config_dirs()


def resolve_path(name: str, base_dir=None, key: str = "library_file") -> Path:
    """Resolve a file name: absolute, else relative to ``base_dir`` (the config file's folder or the node's
    config_dir), the working directory (and its config/), or the shipped configs (shipped_config_dirs).
    A name starting with ``config/`` (as the README writes the shipped ones) is also looked up without it
    in the shipped config folders, so ``load_filter("config/quadrotor.yaml")`` works outside the checkout."""
    p = Path(os.path.expanduser(str(name)))
    if p.is_absolute():
        if p.is_file():
            return p
        raise ConfigError(f"{key}: file not found: {p}")
    dirs = _search_dirs(base_dir)
    candidates = [d / p for d in dirs]
    if p.parts[:1] == ("config",) and len(p.parts) > 1:
        candidates += [d / Path(*p.parts[1:]) for d in shipped_config_dirs()]
    for c in candidates:
        if c.is_file():
            return c.resolve()
    hint = ""
    if key == "library_file":
        hint = ("; a relative library_file is looked up beside the node's config_dir first: start the node with "
                "-p config_dir:=<the folder of your files> (ros2 run ... --ros-args --params-file f.yaml -p "
                "config_dir:=$(dirname f.yaml)), or give an absolute path")
    raise ConfigError(f"{key}: file '{name}' not found (looked in {[str(d) for d in dirs]}){hint}")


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

    Every key of parameters.SCHEMA (kinds 'filter' and 'method') is checked there, one check per key,
    and absent keys take its default; here: unknown keys (errors unless listed in extra_keys), keys of
    another method (accepted at their default only, so a node that declares every parameter can pass them
    all), and what spans keys (horizon >= dt, the library, list lengths by the model's sizes).
    """
    if not isinstance(cfg, dict):
        raise ConfigError("filter configuration must be a mapping")
    own_keys = set(parameters.names("filter")) | set(parameters.names("method"))
    known = own_keys | set(extra_keys)
    unknown = set(cfg) - known
    if unknown:
        key = sorted(unknown)[0]
        near = difflib.get_close_matches(key, sorted(known | NODE_ONLY_KEYS), n=1, cutoff=0.75)
        hint = f"; did you mean '{near[0]}'?" if near else ""
        raise ConfigError(f"{key}: unknown parameter{hint} (filter parameters: {sorted(FILTER_KEYS)}; method "
                          f"parameters: {sorted(parameters.names('method'))}; node parameters: {sorted(extra_keys)})")
    v = {key: parameters.value(cfg, key) for key in parameters.SCHEMA if key in own_keys}
    method = v["method"]
    for key in sorted(set(cfg) & own_keys):
        applies = parameters.SCHEMA[key].methods
        if applies and method not in applies and v[key] != parameters.SCHEMA[key].default:
            mine = sorted(parameters.method_keys(method))
            raise ConfigError(f"{key}: does not apply to method '{method}' (only to {list(applies)}; its own keys: "
                              f"{mine or 'none'})")
    options = {methods.short_name(method, key): v[key] for key in methods.METHOD_OPTIONS[method]}
    if v["model"] is None:
        raise ConfigError("model: missing")
    try:
        model = make_model(v["model"], **v["model_params"])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    dt, horizon = v["dt"], v["horizon"]
    if not horizon >= dt:
        raise ConfigError(f"horizon: must be >= dt ({dt}), got {horizon}")
    if v["library"] is not None:
        entries, key = v["library"], "library"
    elif v["library_file"] is not None:
        lib_path = resolve_path(v["library_file"], base_dir)
        entries, key = load_library_entries(lib_path), f"library_file({lib_path.name}).policies"
    else:
        raise ConfigError("library_file: missing (or give 'library' inline)")
    if v["library_count"]:
        entries = override_count(entries, v["library_count"], key)
    entries = _method_entries(method, v, entries, key)
    try:
        library = build_library(entries, model, default_alpha=v["alpha"], key=key)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    hp = v["halfplanes"]
    if len(hp) % 4:
        raise ConfigError(f"halfplanes: flat list of [nx, ny, nz, offset] quadruples, got {len(hp)} numbers")

    def bounds(key):
        raw = v[key]
        if raw is None:
            return None
        if len(raw) != model.n:
            raise ConfigError(f"{key}: must list {model.n} values (null for none) in order {list(model.state_names)}")
        default = -np.inf if key == "state_lower" else np.inf
        return [default if x is None else float(x) for x in raw]

    fallback = v["fallback_command"]
    if fallback is not None and len(fallback) != model.m:
        raise ConfigError(f"fallback_command: must list {model.m} values in order {list(model.input_names)}")
    try:
        params = make_params(model, library, robot_radius=v["robot_radius"],
                             halfplanes=np.asarray(hp, float).reshape(-1, 4) if hp else None,
                             state_lower=bounds("state_lower"), state_upper=bounds("state_upper"),
                             fallback_u=fallback, barrier_margin=v["barrier_margin"],
                             obstacle_box=v["obstacle_box"], sensing_range=v["sensing_range"],
                             unseen_obstacle_speed=v["unseen_obstacle_speed"],
                             unseen_obstacle_radius=v["unseen_obstacle_radius"],
                             unseen_obstacle_window=np.inf if v["unseen_obstacle_window"] == 0 else v["unseen_obstacle_window"],
                             uncertified_hysteresis=v["uncertified_hysteresis"],
                             uncertified_h_hysteresis=v["uncertified_h_hysteresis"],
                             position_error_bound=v["position_error_bound"],
                             obstacle_position_error_bound=v["obstacle_position_error_bound"],
                             obstacle_velocity_error_bound=v["obstacle_velocity_error_bound"],
                             map_obstacles_exact=v["map_obstacles_exact"],
                             friction_error_bound=v["friction_error_bound"], friction_floor=v["friction_floor"])
    except ValueError as exc:
        raise ConfigError(str(exc)) from None
    spec = FilterSpec(model=model, library=library, horizon_steps=int(round(horizon / dt)), dt=dt,
                      integrator=v["integrator"], max_obstacles=v["max_obstacles"], max_plan=v["max_plan"],
                      max_path=v["max_path"], unroll=v["unroll"], qp_backend=v["qp_backend"],
                      qp_solver=v["qp_solver"], gradient=v["gradient"], policy_hold=v["policy_hold"],
                      cbf_condition=v["cbf_condition"], tangent_layout=v["tangent_layout"],
                      verify_step=v["verify_step"], rollout_output=v["rollout_output"],
                      uncertified_selection=v["uncertified_selection"],
                      moving_obstacle_margin=float(v["moving_obstacle_margin"]),
                      rollout_precision=v["rollout_precision"], policy_chunk=v["policy_chunk"])
    try:
        return methods.build(method, spec, params, options)
    except ValueError as exc:
        raise ConfigError(str(exc)) from None


def _method_entries(method: str, v: dict, entries, key: str) -> list:
    """The library entries a method uses: all of them, or the named backup (and nominal) policies."""
    use = methods.POLICY_USE[method]
    if use == "library":
        return entries
    if not isinstance(entries, list):
        raise ConfigError(f"{key}: must be a non-empty list of policies")
    names = [e.get("name") for e in entries if isinstance(e, dict)]
    wanted = [("backup_policy", v["backup_policy"])]
    if use == "backup+nominal":
        wanted.append(("nominal_policy", v["nominal_policy"]))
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
    if not path.is_file() and not path.is_absolute():
        path = resolve_path(str(path), key="config")       # a shipped config named as in the README
    params = dict(node_parameters(load_yaml(path, key=str(path)), node_name, str(path)))
    for k, v in (overrides or {}).items():
        if v is None:
            params.pop(k, None)
        else:
            params[k] = v
    return build_filter(params, base_dir=path.parent, extra_keys=NODE_ONLY_KEYS)
