"""One highway trial (Table I): the row's filter, the nominal planner, the closed loop; its TrialResult."""
from __future__ import annotations

import dataclasses
from pathlib import Path

import numpy as np

from ..trials import count_fallbacks

EPISODE_STEPS = 280            # 14 s at dt = 0.05
STOP_TERMINAL_SPEED = 0.5      # m/s: Backup CBF's terminal set for pi_stop (no invariant set is known for lane changes)


@dataclasses.dataclass
class TrialResult:
    method: str
    fallback: str
    trial: int
    v_ref: float
    failure: str | None
    infeasible_steps: int          # steps without any certified policy (all H_T <= 0)
    qp_fallback_steps: int         # certified policy, QP infeasible: the policy's own control applied
    steps: int
    ms: list
    min_clearance: float
    final_x: float
    perception_scale: float = 0.0      # the level of the perception model (0: exact perception)


def filter_for(method: str, fallback: str, config_dir: Path, extra: dict | None = None):
    """The filter of one table row (method display name, fallback policy name or 'library'); ``extra``:
    more overrides (the robust margin of a ``+robust`` row)."""
    from ...config import load_filter
    from ..rows import overrides

    cfg = config_dir / "highway.yaml"
    extra = extra or {}
    if fallback == "library":
        ov = {"method": "pl_cbf"} if method == "PL-CBF" else overrides(method, fallback)
        return load_filter(cfg, overrides=ov | extra)
    ov = overrides(method, fallback) | extra
    if ov["method"] == "backup_cbf" and fallback == "stop":
        # braking to rest is the one backup with a known terminal set here: at rest (V <= 0.5 m/s) in its lane
        ov["backup_cbf_terminal_speed"] = STOP_TERMINAL_SPEED
    return load_filter(cfg, overrides=ov)


def planner(v_ref: float, kind: str):
    if kind == "mpcc":
        from ...scenarios.mpcc import MPCCPlanner

        return MPCCPlanner(v_ref=v_ref)
    from ...scenarios.highway import LaneKeepPlanner

    return LaneKeepPlanner(v_ref=v_ref)


_WORKER: dict = {}


def init_worker(config_dir: str, planner: str, library: str | None = None, overrides: dict | None = None):
    """``library``: a policy library file for the rows with fallback 'library' (default: highway.yaml's);
    ``overrides``: filter parameters set on every row's filter (e.g. friction_error_bound)."""
    from ...precision import configure_cpu_runtime, enable_x64

    configure_cpu_runtime()
    enable_x64()
    _WORKER.update(config_dir=config_dir, planner=planner, library=library, overrides=dict(overrides or {}),
                   filters={})


def run_trial(job) -> TrialResult:
    """One (method, fallback, trial, seed, v_ref[, steps[, perception spec]]) job in this process (filters
    cached per process). A perception spec (experiments/perception_spec.py) runs the trial under that
    perception model; a fallback ending in ``+robust`` adds the spec's robust margin to the row's filter."""
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.highway import HighwayWorld, sample_layout
    from ..perception_spec import episode_perception, robust_overrides, split_robust

    method, fallback, trial, seed, v_ref, *rest = job
    steps = rest[0] if rest else EPISODE_STEPS
    spec = rest[1] if len(rest) > 1 else None
    own, robust = split_robust(fallback)
    extra = robust_overrides(spec, robust)
    if own == "library" and _WORKER.get("library"):
        extra = {**extra, "library_file": str(_WORKER["library"])}
    extra = {**extra, **_WORKER.get("overrides", {})}
    key = (method, fallback, tuple(sorted(extra.items())))
    filters = _WORKER["filters"]
    if key not in filters:
        filters[key] = filter_for(method, own, Path(_WORKER["config_dir"]), extra)
    filt = filters[key]
    filt.reset()                       # methods with a commitment (gatekeeper) start each episode afresh
    layout = sample_layout(np.random.default_rng([seed, trial]))
    world = HighwayWorld(obstacles=layout, v0=v_ref)
    set_v_ref(filt, v_ref)
    ep = run_episode(world, planner(v_ref, _WORKER["planner"]), filt, steps=steps, stop_on_collision=True,
                     perception=episode_perception(spec, world, seed, trial, filt.spec.model))
    lost, qp_fb = count_fallbacks(ep.H, ep.status)
    return TrialResult(method, fallback, trial, v_ref, ep.failure, lost, qp_fb,
                       int(len(ep.u)), [float(v) for v in ep.filter_ms[1:]], float(np.min(ep.clearance)),
                       float(ep.states[-1][0]), float(spec["scale"]) if spec is not None else 0.0)


def set_v_ref(filt, v_ref: float):
    """The lane-keeping fallback inside the nominal policy tracks the scenario's v_ref."""
    params = filt.params
    groups = []
    for g in params.policy_params:
        g = dict(g)
        if "plan_or_lane_keep" in g:
            sub = dict(g["plan_or_lane_keep"])
            sub["v_ref"] = np.full_like(np.asarray(sub["v_ref"]), v_ref)
            g["plan_or_lane_keep"] = sub
        groups.append(g)
    filt.params = params._replace(policy_params=tuple(groups))
