"""`plcbf-eval highway|quadrotor --perception FILE`: the perception file and its scaled levels.

A perception file (config/highway_perception.yaml, config/quadrotor_perception.yaml) has two mappings:

  perception:  the perception model of the simulated world (scenarios/perception.py: state_noise by state
               name, obstacle errors, latency, drops, friction bias and delay)
  robust:      the robust margin of the filter rows marked ``+robust`` (position_error_bound,
               obstacle_position_error_bound, obstacle_velocity_error_bound: constraints.error_margin)

A level s of a sweep (``--perception-scales``) multiplies every error of both by s (0: exact perception and
no margin). A spec is a plain dict (it travels in the trial jobs to worker processes):
{"file": name, "scale": s, "perception": {...}, "robust": {...}}.
"""
from __future__ import annotations

from pathlib import Path

from . import UsageError

ROBUST_KEYS = ("position_error_bound", "obstacle_position_error_bound", "obstacle_velocity_error_bound",
               "friction_error_bound")
FIXED_KEYS = ("friction_floor", "map_obstacles_exact")     # robust settings that do not scale with the level
FLAG_KEYS = ("map_obstacles_exact",)
ROBUST = "+robust"            # suffix of a row's fallback: the row's filter with the file's robust margin


def load_spec(path, state_names) -> dict:
    """The validated spec of a perception file at scale 1; UsageError naming the file and the key."""
    from ..config import load_yaml
    from ..scenarios.perception import PerceptionModel

    path = Path(path)
    if not path.is_file():
        raise UsageError(f"--perception: no such file {path}")
    raw = load_yaml(path, key=str(path)) or {}
    unknown = sorted(set(raw) - {"perception", "robust"})
    if unknown:
        raise UsageError(f"--perception {path}: unknown section(s) {unknown}; known: perception, robust")
    try:
        model = PerceptionModel.from_dict(raw.get("perception"), state_names)
    except ValueError as exc:
        raise UsageError(f"--perception {path}: {exc}") from None
    robust = dict(raw.get("robust") or {})
    bad = sorted(set(robust) - set(ROBUST_KEYS) - set(FIXED_KEYS))
    if bad:
        raise UsageError(f"--perception {path}: robust: unknown key(s) {bad}; known: {list(ROBUST_KEYS + FIXED_KEYS)}")
    for k, v in robust.items():
        if k in FLAG_KEYS:
            if not isinstance(v, bool):
                raise UsageError(f"--perception {path}: robust.{k}: must be true or false, got {v!r}")
        elif isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
            raise UsageError(f"--perception {path}: robust.{k}: must be a number >= 0, got {v!r}")
    return {"file": path.name, "scale": 1.0, "perception": model.to_dict(),
            "robust": {k: float(robust.get(k, 0.0)) for k in ROBUST_KEYS},
            "fixed": {k: (robust[k] if k in FLAG_KEYS else float(robust[k])) for k in FIXED_KEYS if k in robust}}


def at_scale(spec: dict, s: float) -> dict:
    """The spec with every perception error and every robust bound multiplied by s."""
    from ..scenarios.perception import PerceptionModel

    model = PerceptionModel(**spec["perception"]).scaled(s)
    return spec | {"scale": float(s), "perception": model.to_dict(),
                   "robust": {k: v * s for k, v in spec["robust"].items()}}


def parse_scales(text: str) -> list:
    try:
        scales = [float(v) for v in text.split(",") if v.strip()]
    except ValueError:
        raise UsageError(f"--perception-scales: comma-separated numbers >= 0, got {text!r}") from None
    if not scales or any(not s >= 0 for s in scales):
        raise UsageError(f"--perception-scales: comma-separated numbers >= 0, got {text!r}")
    return scales


def episode_perception(spec, world, seed: int, trial: int, filter_model):
    """The Perception of one trial under ``spec`` (None: exact), seeded by (seed, trial) only."""
    import numpy as np

    from ..scenarios.perception import PERCEPTION_STREAM, PerceptionModel, perception_for

    if spec is None:
        return None
    return perception_for(PerceptionModel(**spec["perception"]), world,
                          np.random.default_rng([seed, trial, PERCEPTION_STREAM]), filter_model)


def split_robust(fallback: str):
    """(the row's own fallback, robust?) of a fallback string."""
    return (fallback[:-len(ROBUST)], True) if fallback.endswith(ROBUST) else (fallback, False)


def robust_overrides(spec, robust: bool) -> dict:
    return (dict(spec["robust"]) | dict(spec.get("fixed", {}))) if (robust and spec is not None) else {}


def copy_as_robust(results, robust_rows):
    """At level 0 the +robust rows are their own rows exactly (no error, no margin: the same compiled step,
    constraints.make_error_bound gives None): their results as copies under the +robust fallback, instead of
    running the same closed loops twice."""
    import dataclasses

    out = []
    for m, fb in robust_rows:
        own = split_robust(fb)[0]
        out += [dataclasses.replace(r, fallback=fb) for r in results if r.method == m and r.fallback == own]
    return out
