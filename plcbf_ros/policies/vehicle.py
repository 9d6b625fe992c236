"""Fallback policies of the highway vehicle (paper Sec. VI-B): stop, lane change, nominal/lane keep.

All act through the input rates [delta_dot, tau_dot] as first-order tracking of a steering and a
torque target (k_delta, k_tau), saturated by the input box.
"""
from __future__ import annotations

import jax.numpy as jnp

from ..core.registry import register_policy

G = 9.81
WHEELBASE = 2.8          # a + b of the reference vehicle
R_WHEEL = 0.35
MASS = 2500.0
DELTA_MAX = 0.3490658503988659    # 20 deg


def _track(delta_des, tau_des, x, params):
    return jnp.stack([params["k_delta"] * (jnp.clip(delta_des, -DELTA_MAX, DELTA_MAX) - x[6]),
                      params["k_tau"] * (tau_des - x[7])])


def _lateral_steer(x, target_y, params, mu):
    """Steering that drives py to target_y with a friction-limited lateral acceleration.

    a_y = clip(kp e_y - kd v_y, +-a_frac mu g) with v_y = V sin(psi + beta); r_des = a_y / V;
    delta = L r_des / V + k_r (r_des - r) - k_psi psi, with V floored at 1 m/s in both divisions.
    """
    py, psi, r, beta, V = x[1], x[2], x[3], x[4], x[5]
    Vs = jnp.maximum(V, 1.0)
    v_lat = V * jnp.sin(psi + beta)
    a_lim = params["a_frac"] * mu * G
    a_y = jnp.clip(params["kp"] * (target_y - py) - params["kd"] * v_lat, -a_lim, a_lim)
    r_des = a_y / Vs
    return WHEELBASE * r_des / Vs + params["k_r"] * (r_des - r) - params["k_psi"] * psi


LATERAL = {"kp": "scalar", "kd": "scalar", "a_frac": "scalar", "k_r": "scalar", "k_psi": "scalar",
           "k_delta": "scalar", "k_tau": "scalar"}
TRACK_DOC = {"k_delta": ("1/s", "rate at which the steering angle tracks its target"),
             "k_tau": ("1/s", "rate at which the wheel torque tracks its target")}
LATERAL_DOC = {"kp": ("1/s^2", "lateral position gain toward the lane centre"),
               "kd": ("1/s", "lateral velocity damping"),
               "a_frac": ("-", "lateral acceleration limit as a fraction of mu g"),
               "k_r": ("s", "yaw-rate feedback into the steering (rad per rad/s)"),
               "k_psi": ("-", "heading feedback into the steering (rad per rad)"), **TRACK_DOC}
LATERAL_DEFAULTS = {"kp": 4.0, "kd": 3.0, "a_frac": 1.2, "k_r": 0.3, "k_psi": 0.2, "k_delta": 20.0, "k_tau": 20.0}


@register_policy("brake", schema={"tau_brake": "scalar", "k_delta": "scalar", "k_tau": "scalar"},
                 models=("vehicle",), defaults={"tau_brake": -4000.0, "k_delta": 8.0, "k_tau": 20.0},
                 doc={"tau_brake": ("N m", "the wheel torque target (negative: braking)"), **TRACK_DOC})
def vehicle_brake(x, k, params, ctx):
    """pi_stop: maximum braking torque (friction-limited by eq. 25 in the model), wheel straight."""
    return _track(0.0, params["tau_brake"], x, params)


@register_policy("lane_change", schema={"target_y": "scalar", **LATERAL}, models=("vehicle",),
                 defaults=LATERAL_DEFAULTS,
                 doc={"target_y": ("m", "lateral position py of the target lane's centre"), **LATERAL_DOC})
def vehicle_lane_change(x, k, params, ctx):
    """pi_left / pi_right: change to the lane centred at target_y; zero torque holds the speed."""
    return _track(_lateral_steer(x, params["target_y"], params, ctx.mu), 0.0, x, params)


@register_policy("plan_or_lane_keep", schema={"lane_width": "scalar", "v_ref": "scalar", "k_v": "scalar",
                                              "hold_last": "scalar", **LATERAL},
                 models=("vehicle",), defaults={**LATERAL_DEFAULTS, "lane_width": 4.0, "v_ref": 10.0, "k_v": 1.0,
                                                "hold_last": 1.0},
                 doc={"lane_width": ("m", "lane width: lane centres at multiples of it"),
                      "v_ref": ("m/s", "speed kept without a plan"),
                      "k_v": ("1/s", "speed gain: torque target k_v (v_ref - V) m r_wheel"),
                      "hold_last": ("flag", "past the plan's end: 1 holds its last input, 0 gives zero input"),
                      **LATERAL_DOC})
def vehicle_nominal(x, k, params, ctx):
    """pi_nom: the planner's plan (open loop, see ``nominal``) when one was received; otherwise
    lane keeping: hold the nearest lane centre and track v_ref (torque from a speed P-loop)."""
    idx = jnp.clip(k, 0, jnp.maximum(ctx.plan_len - 1, 0))
    u_plan = jnp.where((k >= ctx.plan_len) & (params["hold_last"] < 0.5), 0.0, ctx.plan[idx])
    lane_y = params["lane_width"] * jnp.round(x[1] / params["lane_width"])
    tau_des = params["k_v"] * (params["v_ref"] - x[5]) * MASS * R_WHEEL
    u_keep = _track(_lateral_steer(x, lane_y, params, ctx.mu), tau_des, x, params)
    return jnp.where(ctx.has_plan, u_plan, u_keep)


@register_policy("swerve", schema={"target_y": "scalar", "tau": "scalar", "switch_step": "scalar", "target_y2": "scalar",
                                   "a_frac2": "scalar", "tau2": "scalar", **LATERAL},
                 models=("vehicle",),
                 defaults={**LATERAL_DEFAULTS, "tau": 0.0, "switch_step": 1e6, "target_y2": 0.0, "a_frac2": 1.2,
                           "tau2": 0.0},
                 doc={"target_y": ("m", "first stage: lateral position py driven to (a lane centre, or between)"),
                      "tau": ("N m", "first stage: wheel torque target (negative: braking)"),
                      "switch_step": ("steps", "rollout step of the second stage (1e6: never)"),
                      "target_y2": ("m", "second stage: lateral position py driven to"),
                      "a_frac2": ("-", "second stage: lateral acceleration limit as a fraction of mu g"),
                      "tau2": ("N m", "second stage: wheel torque target"), **LATERAL_DOC})
def vehicle_swerve(x, k, params, ctx):
    """Two-stage lateral maneuver: a lane change with a torque target, to any lateral position, at any
    lateral rate. By the rollout step k: drive py to target_y with the lateral acceleration limit
    a_frac mu g and the torque target tau for k < switch_step, then to target_y2 (a_frac2, tau2).
    Brake-and-swerve (tau < 0), partial lane changes (target_y between lane centres), braking in lane
    (target_y = the lane's centre) and lane changes at several lateral rates are its cases; with the
    defaults (tau = 0, no switch) it is lane_change."""
    early = k < params["switch_step"]
    y = jnp.where(early, params["target_y"], params["target_y2"])
    a = jnp.where(early, params["a_frac"], params["a_frac2"])
    tau = jnp.where(early, params["tau"], params["tau2"])
    return _track(_lateral_steer(x, y, {**params, "a_frac": a}, ctx.mu), tau, x, params)
