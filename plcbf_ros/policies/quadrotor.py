"""Fallback policies of the warehouse quadrotor (paper Sec. VI-C): evasive headings, stop, waypoint
nominal and retrace.

Every policy commands a planar acceleration a_xy, holds the altitude and the yaw, and ends in the same
attitude loop (the research code's gains), for the state order of models/quadrotor.py:
  a_xy <- a_xy * min(1, a_max / ||a_xy||)                       (xy saturation)
  a_z = kp_z (z_ref - z) - kd_z vz
  theta_des = a_x / g,  phi_des = -a_y / g,  F = m a_z
  torque_theta = Iy (k_ang (theta_des - theta) - kd_ang q),  torque_phi = Ix (k_ang (phi_des - phi) - kd_ang p)
  torque_psi = Iz (-k_ang psi - kd_ang r),  u = B2^-1 [F, torque_theta, torque_phi, torque_psi]
(then clipped to the motor box by the rollout). The airframe is the reference one (QuadrotorParams()).

Waypoint policies read the nominal planner's path (PolicyContext.path: the waypoints visited so far,
the last valid row the current target). Without a path they stop.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np

from ..core.registry import register_policy
from ..models.quadrotor import (IP, IPHI, IPSI, IQ, IR, ITHETA, IVX, IVY, IVZ, IX, IY, IZ, QuadrotorParams,
                        wrench_matrix)

_AIRFRAME = QuadrotorParams()
_B2_INV = np.linalg.inv(wrench_matrix(_AIRFRAME))

ATTITUDE = {"a_max": "scalar", "k_ang": "scalar", "kd_ang": "scalar", "kp_z": "scalar", "kd_z": "scalar",
            "z_ref": "scalar"}
ATTITUDE_DEFAULTS = {"a_max": 8.0, "k_ang": 10.0, "kd_ang": 4.0, "kp_z": 4.0, "kd_z": 3.0, "z_ref": 0.0}
ATTITUDE_DOC = {"a_max": ("m/s^2", "planar acceleration limit (||a_xy|| saturated to it)"),
                "k_ang": ("1/s^2", "attitude gain"), "kd_ang": ("1/s", "angular rate damping"),
                "kp_z": ("1/s^2", "altitude gain"), "kd_z": ("1/s", "vertical velocity damping"),
                "z_ref": ("m", "altitude held")}
KP_V = ("1/s", "velocity tracking gain: a_xy = kp_v (v_des - v_xy)")
KP_STOP = ("1/s", "braking gain without a path: a_xy = -kp_stop v_xy")
QUAD = ("quadrotor",)


def _safe_unit(v):
    n2 = jnp.sum(v * v)
    ok = n2 > 1e-18
    n = jnp.sqrt(jnp.where(ok, n2, 1.0))
    return jnp.where(ok, v / n, 0.0), jnp.where(ok, n, 0.0)


def _sqrt_pos(v):
    """sqrt with a finite derivative at 0 (forward-mode tangents pass through the rollouts)."""
    return jnp.sqrt(jnp.maximum(v, 1e-12))


def accel_to_input(x, a_xy, params):
    """Motor forces u (4,) that track the planar acceleration a_xy (saturated to a_max) at constant
    altitude and yaw (the attitude loop of the module docstring)."""
    p = _AIRFRAME
    n2 = jnp.sum(a_xy * a_xy)
    scale = jnp.where(n2 > params["a_max"] ** 2, params["a_max"] / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 1.0)
    ax, ay = a_xy[0] * scale, a_xy[1] * scale
    az = params["kp_z"] * (params["z_ref"] - x[IZ]) - params["kd_z"] * x[IVZ]
    theta_des, phi_des = ax / p.g, -ay / p.g
    wrench = jnp.stack([p.mass * az,
                        p.Iy * (params["k_ang"] * (theta_des - x[ITHETA]) - params["kd_ang"] * x[IQ]),
                        p.Ix * (params["k_ang"] * (phi_des - x[IPHI]) - params["kd_ang"] * x[IP]),
                        p.Iz * (params["k_ang"] * (0.0 - x[IPSI]) - params["kd_ang"] * x[IR])])
    return jnp.asarray(_B2_INV, x.dtype) @ wrench


def _v_xy(x):
    return jnp.stack([x[IVX], x[IVY]])


def _p_xy(x):
    return jnp.stack([x[IX], x[IY]])


def _expand_headings(params: dict, count: int) -> list:
    """count headings offset + 2 pi i / count, i = 0..count-1 (uniform on [0, 2 pi), the first along +x
    when the entry's ``heading`` offset is 0)."""
    raw = params.get("heading", 0.0)
    if isinstance(raw, bool) or not isinstance(raw, (int, float)):
        raise ValueError(f"heading (the offset of the first heading) must be a number, got {raw!r}")
    offset = float(raw)
    return [{**params, "heading": offset + 2.0 * math.pi * i / count} for i in range(count)]


@register_policy("heading", schema={"heading": "scalar", "speed": "scalar", "kp_v": "scalar", **ATTITUDE},
                 models=QUAD, defaults={"heading": 0.0, "speed": 3.0, "kp_v": 7.0, **ATTITUDE_DEFAULTS},
                 expand=_expand_headings,
                 doc={"heading": ("rad", "direction of flight from +x (with count: of the first policy)"),
                      "speed": ("m/s", "speed flown"), "kp_v": KP_V, **ATTITUDE_DOC})
def quad_heading(x, k, params, ctx):
    """Evasive maneuver: track v_des = speed (cos, sin)(heading), a_xy = kp_v (v_des - v_xy)."""
    v_des = params["speed"] * jnp.stack([jnp.cos(params["heading"]), jnp.sin(params["heading"])])
    return accel_to_input(x, params["kp_v"] * (v_des - _v_xy(x)), params)


@register_policy("stop", schema={"kp_v": "scalar", **ATTITUDE}, models=QUAD,
                 defaults={"kp_v": 3.0, **ATTITUDE_DEFAULTS},
                 doc={"kp_v": ("1/s", "braking gain: a_xy = -kp_v v_xy"), **ATTITUDE_DOC})
def quad_stop(x, k, params, ctx):
    """Brake to hover: a_xy = -kp_v v_xy."""
    return accel_to_input(x, -params["kp_v"] * _v_xy(x), params)


def _path(ctx):
    """(path (W, 2), path_len ()) with an empty path when the context has none."""
    if ctx.path is None:
        return jnp.zeros((1, 2)), jnp.asarray(0)
    return ctx.path[:, :2], jnp.asarray(ctx.path_len)


def waypoint_velocity(p, target, prev, params):
    """Segment tracking toward ``target`` along prev -> target (the nominal's law):
    s = unit(target - prev), n = (-s_y, s_x), d = (target - p) . s,
    v_long = sign(d) min(v_max, sqrt(2 a_max |d|)) (d = 0 counts as +),
    v_lat = clip(-k_lat (p - prev) . n, +-v_lat_max), v_des = v_long s + v_lat n scaled to norm <= v_max."""
    s_seg, seg_len = _safe_unit(target - prev)
    s = jnp.where(seg_len > 0, s_seg, _safe_unit(target - p)[0])    # one waypoint: head straight for it
    nrm = jnp.stack([-s[1], s[0]])
    d = jnp.dot(target - p, s)
    v_long = jnp.where(d >= 0, 1.0, -1.0) * jnp.minimum(params["v_max"], _sqrt_pos(2.0 * params["a_max"] * jnp.abs(d)))
    v_lat = jnp.clip(-params["k_lat"] * jnp.dot(p - prev, nrm), -params["v_lat_max"], params["v_lat_max"])
    v_des = v_long * s + v_lat * nrm
    n2 = jnp.sum(v_des * v_des)
    scale = jnp.where(n2 > params["v_max"] ** 2, params["v_max"] / jnp.sqrt(jnp.where(n2 > 0, n2, 1.0)), 1.0)
    return v_des * scale


@register_policy("waypoint", schema={"v_max": "scalar", "kp_v": "scalar", "k_lat": "scalar", "v_lat_max": "scalar",
                                     "kp_stop": "scalar", **ATTITUDE},
                 models=QUAD, defaults={"v_max": 3.5, "kp_v": 7.0, "k_lat": 1.2, "v_lat_max": 2.5, "kp_stop": 3.0,
                                        **ATTITUDE_DEFAULTS},
                 doc={"v_max": ("m/s", "speed limit along and across the segment"), "kp_v": KP_V,
                      "k_lat": ("1/s", "gain back onto the segment"),
                      "v_lat_max": ("m/s", "limit of the speed back onto the segment"), "kp_stop": KP_STOP,
                      **ATTITUDE_DOC})
def quad_waypoint(x, k, params, ctx):
    """pi_nom: track the segment path[-2] -> path[-1] of the nominal planner's path (the target is kept
    over the whole rollout, so the rollout brakes to a stop at the current waypoint). With a single
    waypoint (prev = target) the segment direction is the direction to it; without a path, stop
    (a_xy = -kp_stop v_xy)."""
    path, n = _path(ctx)
    target = path[jnp.maximum(n - 1, 0)]
    prev = path[jnp.maximum(n - 2, 0)]
    v_des = waypoint_velocity(_p_xy(x), target, prev, params)
    a = jnp.where(n > 0, params["kp_v"] * (v_des - _v_xy(x)), -params["kp_stop"] * _v_xy(x))
    return accel_to_input(x, a, params)


def _retrace_init(params, ctx):
    """Start index: the previous waypoint, path_len - 2 (>= 0); -1 without a path."""
    _, n = _path(ctx)
    return jnp.where(n > 0, jnp.maximum(n - 2, 0), -1).astype(float)


@register_policy("retrace", schema={"speed": "scalar", "kp_v": "scalar", "threshold": "scalar", "kp_stop": "scalar",
                                    **ATTITUDE},
                 models=QUAD, defaults={"speed": 2.8, "kp_v": 6.0, "threshold": 1.0, "kp_stop": 3.0,
                                        **ATTITUDE_DEFAULTS},
                 init_state=_retrace_init,
                 doc={"speed": ("m/s", "speed flown back"), "kp_v": KP_V,
                      "threshold": ("m", "distance at which the next earlier waypoint becomes the target"),
                      "kp_stop": KP_STOP, **ATTITUDE_DOC})
def quad_retrace(x, k, params, ctx, idx):
    """Retrace (the single fallback of the paper's baselines): fly back toward path[idx], starting at
    the previous waypoint; v_des = unit(target - p) min(speed, sqrt(2 a_max dist)), a_xy = kp_v (v_des - v);
    when dist < threshold and idx > 0 the memory idx steps back one waypoint for the next step.
    Without a path (idx = -1), stop."""
    path, n = _path(ctx)
    i = jnp.clip(idx, 0, path.shape[0] - 1).astype(jnp.int32)
    target = path[i]
    e, dist = _safe_unit(target - _p_xy(x))
    v_des = e * jnp.minimum(params["speed"], _sqrt_pos(2.0 * params["a_max"] * dist))
    a = jnp.where(idx >= 0, params["kp_v"] * (v_des - _v_xy(x)), -params["kp_stop"] * _v_xy(x))
    idx_next = jnp.where((dist < params["threshold"]) & (idx > 0), idx - 1.0, idx)
    return accel_to_input(x, a, params), idx_next


# ----------------------------------------------------------------------------------------------
# Maneuvers of the recommended library (config/quadrotor_recommended_library.yaml)
# ----------------------------------------------------------------------------------------------
def _expand_maneuvers(params: dict, count: int) -> list:
    """count maneuvers whose ``heading`` is spread: with ``spread`` = 2 pi (the default) uniformly on
    the circle, heading + 2 pi i / count (as ``heading``); with a smaller spread evenly from
    heading - spread / 2 to heading + spread / 2 inclusive (a fan; one maneuver: heading itself)."""
    for key in ("heading", "spread"):
        raw = params.get(key, 0.0)
        if isinstance(raw, bool) or not isinstance(raw, (int, float)):
            raise ValueError(f"{key} must be a number, got {raw!r}")
    base, spread = float(params.get("heading", 0.0)), float(params.get("spread", 2.0 * math.pi))
    if spread >= 2.0 * math.pi - 1e-12:
        return [{**params, "heading": base + 2.0 * math.pi * i / count} for i in range(count)]
    if count == 1:
        return [dict(params)]
    return [{**params, "heading": base - spread / 2 + spread * i / (count - 1)} for i in range(count)]


def _maneuver_init(params, ctx):
    return jnp.zeros(())       # replaced at k = 0 by the first-stage direction


def retreat_direction(x, params, ctx):
    """atan2 of -v_xy (opposite the planar velocity); below v_eps, of p - path[-1] (away from the
    nominal path's current target); at rest without a path (or on the target), 0 (+x). NaN-free."""
    v = _v_xy(x)
    path, n = _path(ctx)
    away = jnp.where(n > 0, _p_xy(x) - path[jnp.maximum(n - 1, 0)], 0.0)
    d = jnp.where(jnp.sum(v * v) > params["v_eps"] ** 2, -v, away)
    d = jnp.where(jnp.sum(d * d) > 1e-18, d, jnp.stack([jnp.ones_like(v[0]), jnp.zeros_like(v[0])]))
    return jnp.arctan2(d[1], d[0])


@register_policy("maneuver", schema={"heading": "scalar", "speed": "scalar", "kp_v": "scalar", "switch_step": "scalar",
                                     "turn": "scalar", "speed2": "scalar", "reverse": "scalar", "spread": "scalar",
                                     "v_eps": "scalar", **ATTITUDE},
                 models=QUAD, defaults={"heading": 0.0, "speed": 3.0, "kp_v": 1.5, "switch_step": 1e6, "turn": 0.0,
                                        "speed2": 0.0, "reverse": 0.0, "spread": 2.0 * math.pi, "v_eps": 0.1,
                                        **ATTITUDE_DEFAULTS},
                 expand=_expand_maneuvers, init_state=_maneuver_init,
                 doc={"heading": ("rad", "first-stage direction from +x (reverse = 1: turn from the retreat direction)"),
                      "speed": ("m/s", "first-stage speed (0: stop and hover)"), "kp_v": KP_V,
                      "switch_step": ("steps", "rollout step of the second stage (1e6: never)"),
                      "turn": ("rad", "second-stage direction relative to the first"),
                      "speed2": ("m/s", "second-stage speed (0: brake)"),
                      "reverse": ("flag", "1: the first stage starts from the retreat direction"),
                      "spread": ("rad", "with count: the fan of headings (2 pi: the whole circle)"),
                      "v_eps": ("m/s", "speed below which the retreat is away from the path's target"),
                      **ATTITUDE_DOC})
def quad_maneuver(x, k, params, ctx, psi1):
    """Two-stage maneuver: a constant heading, stop/hover, swerve-then-brake and retreat are its cases.
    At k = 0 remember the first-stage direction psi_1 = heading, or with reverse = 1
    psi_1 = heading + retreat_direction(x_0) (a retreat, turned by heading); then by the rollout step k
      v_des = speed (cos, sin)(psi_1)                for k < switch_step,
      v_des = speed2 (cos, sin)(psi_1 + turn)        for k >= switch_step,
    and a_xy = kp_v (v_des - v_xy). The default switch_step (1e6) never switches: a constant heading;
    speed = 0 is stop; speed2 = 0 (the default) after a finite switch_step is swerve-then-brake."""
    first = params["heading"] + jnp.where(params["reverse"] > 0.5, retreat_direction(x, params, ctx), 0.0)
    psi1 = jnp.where(k == 0, first, psi1)
    early = k < params["switch_step"]
    ang = jnp.where(early, psi1, psi1 + params["turn"])
    v_des = jnp.where(early, params["speed"], params["speed2"]) * jnp.stack([jnp.cos(ang), jnp.sin(ang)])
    return accel_to_input(x, params["kp_v"] * (v_des - _v_xy(x)), params), psi1
