"""Fallback policies of the planar double integrator (paper Sec. VI-A): stop, go_to_goal, brake_and_swerve."""
from __future__ import annotations

import jax.numpy as jnp

from ..core.registry import register_policy


V_EPS = ("m/s", "speed below which the braking is proportional to it (smooths sign(v))")


@register_policy("stop", schema={"v_eps": "scalar"}, models=("double_integrator",), defaults={"v_eps": 0.1},
                 doc={"v_eps": V_EPS})
def di_stop(x, k, params, ctx):
    """pi_stop = -a_max sign(v) per axis until rest, smoothed: -a_max clip(v / v_eps, -1, 1)."""
    v = x[2:4]
    return -ctx.u_max * jnp.clip(v / params["v_eps"], -1.0, 1.0)


@register_policy("go_to_goal", schema={"goal": "position", "kp": "scalar", "kd": "scalar"},
                 models=("double_integrator",), defaults={"kp": 0.5, "kd": 1.0},
                 doc={"goal": ("m", "the goal position [px, py]"), "kp": ("1/s^2", "position gain"),
                      "kd": ("1/s", "velocity damping")})
def di_go_to_goal(x, k, params, ctx):
    """PD attraction to a fixed goal, u = kp (goal - p) - kd v (saturated by the box)."""
    return params["kp"] * (params["goal"] - x[0:2]) - params["kd"] * x[2:4]


@register_policy("brake_and_swerve", schema={"u": "input", "v_eps": "scalar"}, models=("double_integrator",),
                 defaults={"v_eps": 0.1},
                 doc={"u": ("m/s^2", "the constant acceleration [ax, ay]; a zero component brakes that axis"),
                      "v_eps": V_EPS})
def di_brake_and_swerve(x, k, params, ctx):
    """Brake along the axes where ``u`` is zero (pi_stop's smoothed -a_max clip(v / v_eps)), apply the
    constant ``u`` along the others: u = [0, 0.5] brakes in x while accelerating in +y (a swerve that
    sheds speed), which neither pi_stop nor pi_up can do alone."""
    v = x[2:4]
    brake = -ctx.u_max * jnp.clip(v / params["v_eps"], -1.0, 1.0)
    return jnp.where(params["u"] != 0.0, params["u"], brake)
