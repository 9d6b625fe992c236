"""One warehouse quadrotor trial (Table II): the row's filter, the waypoint planner, the closed loop; its TrialResult."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

LIBRARIES = {"PL-CBF": "quadrotor_library.yaml", "PL-CBF+stop": "quadrotor_library_stop.yaml",
             "MI-MPC": "quadrotor_library.yaml"}
BASELINE_LIBRARY = "quadrotor_baseline_library.yaml"      # retrace + the waypoint nominal
PAPER_CONFIG = "quadrotor_paper.yaml"     # the paper rows' configuration (config/quadrotor.yaml: the recommended one)
BASELINES = ("mps", "gatekeeper", "backup_cbf", "pcbf", "mi_mpc")


@dataclasses.dataclass
class TrialResult:
    method: str
    fallback: str
    trial: int
    failure: str | None
    infeasible_steps: int          # steps without any certified policy (all H_T <= 0)
    qp_fallback_steps: int         # certified policy, QP infeasible: the policy's own control applied
    steps: int
    ms: list
    min_clearance: float
    final_xy: list
    waypoint_index: int            # the nominal planner's target index at the end
    max_sensed: int                # most dynamic obstacles sensed at once
    dropped_steps: int             # steps where more obstacles were perceived than max_obstacles
    nearest_dropped: float         # smallest surface distance of a dropped obstacle [m] (inf: none dropped)
    first_lost_step: int           # first step without a certified policy (-1: none)
    # progress (a filter that hovers in place is safe and useless)
    waypoints_reached: int = 0     # route waypoints reached, W[1] .. W[8] (the last one: inside the goal radius)
    progress_m: float = 0.0        # arc length along the route of the final position (route_progress)
    mean_speed: float = 0.0        # mean planar speed over the steps flown [m/s]
    fallback_steps: int = 0        # steps whose status is a fallback (Status != OK: no certificate, QP infeasible)
    goal_step: int = -1            # first step that ends inside the goal radius (-1: never)


def route_progress(waypoints, wp_idx: int, p) -> float:
    """Distance flown along the route: the lengths of the segments W[0..wp_idx-1] already completed
    plus the projection of p on the current segment W[wp_idx-1] -> W[wp_idx], clipped to [0, its length]."""
    W = np.asarray(waypoints, float)
    seg = np.diff(W, axis=0)
    lens = np.linalg.norm(seg, axis=1)
    i = int(np.clip(wp_idx, 1, len(W) - 1))
    along = float(np.dot(np.asarray(p, float)[:2] - W[i - 1], seg[i - 1]) / lens[i - 1]) if lens[i - 1] > 0 else 0.0
    return float(np.sum(lens[: i - 1]) + np.clip(along, 0.0, lens[i - 1]))


def progress_fields(world, wp_idx: int, states, status) -> dict:
    """The progress fields of a TrialResult from the states (T + 1, n) and statuses (T,) of a closed loop."""
    from ...core.status import Status

    states = np.asarray(states, float)
    at_goal = [k for k in range(1, len(states)) if world.goal_reached(states[k])]
    reached = int(wp_idx) - 1 + (1 if at_goal else 0)
    speeds = np.hypot(states[1:, 3], states[1:, 4])
    return {"waypoints_reached": reached,
            "progress_m": route_progress(world.waypoints, wp_idx, states[-1]),
            "mean_speed": float(np.mean(speeds)) if len(speeds) else 0.0,
            "fallback_steps": int(np.sum(np.asarray(status) != int(Status.OK))),
            "goal_step": (at_goal[0] - 1) if at_goal else -1}


PARAMS_ROW = "params="          # fallback of a row that evaluates a node parameters file as it is


def params_row(path) -> tuple:
    """(method, fallback) of the row of a node parameters file: named after the file, the file's path
    (absolute, so that any worker finds it) in the fallback string."""
    path = Path(path).resolve()
    if not path.is_file():
        raise FileNotFoundError(f"--params: no such file {path}")
    return path.stem, PARAMS_ROW + str(path)


def row_method_key(method: str, fallback: str) -> str:
    """The method key (pl_cbf, mps, ...) of a row; a parameters-file row reads it from its file."""
    from ...config import load_yaml, node_parameters
    from ..rows import method_key

    if fallback.startswith(PARAMS_ROW):
        path = fallback[len(PARAMS_ROW):]
        return str(node_parameters(load_yaml(path, key=path), "safety_filter", path).get("method", "pl_cbf"))
    return method_key(method)


def fallback_label(fallback: str) -> str:
    """The Fallback column of a row: a parameters-file row shows the file's name, not its path."""
    from ..perception_spec import ROBUST, split_robust

    own, robust = split_robust(fallback)
    label = f"params {Path(own[len(PARAMS_ROW):]).name}" if own.startswith(PARAMS_ROW) else own
    return label + (ROBUST if robust else "")


def filter_for(method: str, fallback: str, config_dir: Path, extra: dict | None = None):
    """The filter of one table row (quadrotor_paper.yaml with the row's method, library and P; a
    parameters-file row: that file, unchanged); ``extra``: more overrides (a ``+robust`` row's margin)."""
    from ...config import load_filter
    from ..rows import method_key, overrides

    extra = extra or {}
    if fallback.startswith(PARAMS_ROW):
        return load_filter(fallback[len(PARAMS_ROW):], overrides=extra or None)
    key = method_key(method)
    if key in ("pl_cbf", "mi_mpc"):
        ov = {"method": key, "library_file": LIBRARIES[method]}
        if key == "mi_mpc":
            ov["verify_step"] = None            # PL-CBF's exact step check; MI-MPC has its own formulation
    else:
        ov = overrides(method, fallback) | {"library_file": BASELINE_LIBRARY}
        if key != "pcbf":
            ov["verify_step"] = None            # PL-CBF/PCBF only (parameters.SCHEMA methods)
    if fallback.startswith("P="):
        ov["library_count"] = int(fallback[2:])
    return load_filter(config_dir / PAPER_CONFIG, overrides=ov | extra)


_WORKER: dict = {}


def init_worker(config_dir: str):
    from ...precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()
    _WORKER.update(config_dir=config_dir, filters={})


def run_trial(job) -> TrialResult:
    """One (method, fallback, trial, seed, steps, sensing range) job in this process (filters cached per process)."""
    from ..trials import count_fallbacks
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.quadrotor import WarehouseWorld, WaypointPlanner

    method, fallback, trial, seed, steps, sensing = job
    key = (method, fallback)
    filters = _WORKER["filters"]
    if key not in filters:
        filters.clear()                       # one compiled filter per process at a time (memory)
        filters[key] = filter_for(method, fallback, Path(_WORKER["config_dir"]))
    filt = filters[key]
    filt.reset()                       # methods with a commitment (gatekeeper) start each episode afresh
    world = WarehouseWorld.sampled(np.random.default_rng([seed, trial]), sensing_range=sensing)
    planner = WaypointPlanner(waypoints=world.waypoints)
    stats = {"max_sensed": 0, "dropped_steps": 0, "nearest_dropped": np.inf}
    cap = filt.spec.max_obstacles

    def on_step(k, x, info):
        t = k * world.dt
        stats["max_sensed"] = max(stats["max_sensed"], int(np.sum(world.sensed_mask(x, t))))
        obs = world.visible_obstacles(x, t)
        if len(obs) > cap:
            d = np.sort(np.hypot(obs[:, 0] - x[0], obs[:, 1] - x[1]) - obs[:, 6])
            stats["dropped_steps"] += 1
            stats["nearest_dropped"] = min(stats["nearest_dropped"], float(d[cap]))

    ep = run_episode(world, planner, filt, steps=steps, stop_on_collision=True, on_step=on_step)
    lost, qp_fb = count_fallbacks(ep.H, ep.status)
    H = np.asarray(ep.H, float).reshape(len(ep.status), -1)
    lost_steps = np.flatnonzero(~np.any(H > 0, axis=1))
    return TrialResult(method, fallback, trial, ep.failure, lost, qp_fb, int(len(ep.u)),
                       [float(v) for v in ep.filter_ms[1:]], float(np.min(ep.clearance)),
                       [float(v) for v in ep.states[-1][:2]], int(planner.wp_idx), stats["max_sensed"],
                       stats["dropped_steps"], float(stats["nearest_dropped"]),
                       int(lost_steps[0]) if len(lost_steps) else -1,
                       **progress_fields(world, planner.wp_idx, ep.states, ep.status))
