"""One warehouse quadrotor trial (Table II): the row's filter, the waypoint planner, the closed loop; its TrialResult."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

LIBRARIES = {"PL-CBF": "quadrotor_library.yaml", "PL-CBF+stop": "quadrotor_library_stop.yaml",
             "MI-MPC": "quadrotor_library.yaml"}
BASELINE_LIBRARY = "quadrotor_baseline_library.yaml"      # retrace + the waypoint nominal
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


def filter_for(method: str, fallback: str, config_dir: Path):
    """The filter of one table row (quadrotor.yaml with the row's method, library and P)."""
    from ...config import load_filter
    from ..rows import method_key, overrides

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
    return load_filter(config_dir / "quadrotor.yaml", overrides=ov)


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
                       int(lost_steps[0]) if len(lost_steps) else -1)
