"""Highway vehicle: planar single-track model with Fiala brush tires (paper eqs. 22-25).

State x = [px, py, psi, r, beta, V, delta, tau], input u = [delta_dot, tau_dot] (control affine:
the actuator states delta, tau integrate the inputs, everything else is drift):

  px' = V cos(psi + beta),  py' = V sin(psi + beta),  psi' = r                       (23)
  r'    = (a (Fxf sin d + Fyf cos d) - b Fyr) / Iz
  beta' = (Fxf sin(d - beta) + Fyf cos(d - beta) - Fxr sin beta + Fyr cos beta) / (m V) - r
  V'    = (Fxf cos(d - beta) - Fyf sin(d - beta) + Fxr cos beta + Fyr sin beta) / m
  alpha_f = atan((V sin beta + a r) / (V cos beta)) - d,  alpha_r = atan((V sin beta - b r) / (V cos beta))
  Fy = -Cc tan(al) + Cc^2 / (3 Fymax) |tan al| tan al - Cc^3 / (27 Fymax^2) tan^3 al  for |al| < al_sl,
       -Fymax sgn(al) beyond,  al_sl = atan(3 Fymax / Cc),  Fymax = sqrt((mu Fz)^2 - gamma Fx^2)   (24)
  Fxf = 0,  Fxr = mu Fzr tanh(tau / (r_w mu Fzr)),  Fzf = m g b / (a + b),  Fzr = m g a / (a + b)   (25)

mu is the friction estimate from the perception snapshot (Env.mu).

Near V = 0 the slip angles and beta' divide by V. We use V_s = (V + sqrt(V^2 + 4 v0^2)) / 2 in
those two places only (V_s >= v0 = 0.5 m/s, V_s / V - 1 ~ (v0 / V)^2: 1.5 % at 4 m/s, 0.25 % at
10 m/s): smooth and finite. V itself is projected to [0, V_max] after each step and the kinematics
use max(V, 0), so a braking car stops and does not creep backwards (RK stages can momentarily see
V < 0 at standstill); delta and tau saturate at their limits (projection as well).
"""
from __future__ import annotations

import dataclasses
import math

import jax.numpy as jnp

from .base import ControlAffineModel

STATE_NAMES = ("px", "py", "psi", "r", "beta", "V", "delta", "tau")
INPUT_NAMES = ("delta_dot", "tau_dot")


@dataclasses.dataclass(frozen=True)
class VehicleParams:
    """Reference-file parameters (../shared/reference/parameters.md, highway section)."""

    m: float = 2500.0
    Iz: float = 5000.0
    a: float = 1.4
    b: float = 1.4
    Cc_f: float = 80000.0
    Cc_r: float = 100000.0
    r_w: float = 0.35
    gamma: float = 0.95
    g: float = 9.81
    delta_max: float = math.radians(20.0)
    delta_rate_max: float = math.radians(50.0)
    tau_max: float = 4000.0
    tau_rate_max: float = 8000.0
    V_max: float = 20.0
    v0: float = 0.5

    @property
    def Fz_f(self) -> float:
        return self.m * self.g * self.b / (self.a + self.b)

    @property
    def Fz_r(self) -> float:
        return self.m * self.g * self.a / (self.a + self.b)


def fiala_lateral_force(alpha, Cc, Fy_max):
    """Fiala brush lateral force (eq. 24); odd in alpha, saturates at +-Fy_max beyond alpha_sl."""
    return fiala_from_tan(jnp.tan(alpha), Cc, Fy_max)


def fiala_from_tan(t, Cc, Fy_max):
    """Eq. 24 written in t = tan(alpha): |alpha| < alpha_sl <=> |t| < 3 Fy_max / Cc for |alpha| < 90 deg,
    and sgn(alpha) = sgn(t). Avoids atan/tan in the rollout's inner loop (same values)."""
    inner = -Cc * t + Cc ** 2 / (3.0 * Fy_max) * jnp.abs(t) * t - Cc ** 3 / (27.0 * Fy_max ** 2) * t ** 3
    return jnp.where(jnp.abs(t) < 3.0 * Fy_max / Cc, inner, -Fy_max * jnp.sign(t))


def rear_longitudinal_force(tau, mu, p: VehicleParams):
    """Friction-limited rear drive/brake force (eq. 25)."""
    cap = mu * p.Fz_r
    return cap * jnp.tanh(tau / (p.r_w * cap))


def slip_angles(x, p: VehicleParams):
    """(alpha_f, alpha_r) of eq. 24 at state x (with the low-speed V_s of the module docstring)."""
    r, beta, V, delta = x[3], x[4], x[5], x[6]
    Vs = 0.5 * (V + jnp.sqrt(V * V + 4.0 * p.v0 ** 2))
    vx = Vs * jnp.cos(beta)
    return jnp.arctan2(Vs * jnp.sin(beta) + p.a * r, vx) - delta, jnp.arctan2(Vs * jnp.sin(beta) - p.b * r, vx)


def tire_forces(x, mu, p: VehicleParams):
    """(Fyf, Fxr, Fyr) at state x for friction mu.

    tan(alpha_f) = (q_f - tan d) / (1 + q_f tan d) with q_f = (V sin b + a r) / (V cos b), and
    tan(alpha_r) = q_r (alpha_r = atan(q_r) is within +-90 deg). alpha_f = atan(q_f) - d can pass 90 deg
    (a spun-out car steering against the slide): there 1 + q_f tan d <= 0, the tyre is saturated (eq. 24:
    |alpha_f| > alpha_sl) and its force is -Fy_max sgn(alpha_f) = -Fy_max sgn(q_f - tan d), not
    -Fy_max sgn(tan(alpha_f)), whose sign is the opposite beyond 90 deg.
    """
    r, beta, V, delta, tau = x[3], x[4], x[5], x[6], x[7]
    Vs = 0.5 * (V + jnp.sqrt(V * V + 4.0 * p.v0 ** 2))
    vx = Vs * jnp.cos(beta)
    vy = Vs * jnp.sin(beta)
    q_f = (vy + p.a * r) / vx
    q_r = (vy - p.b * r) / vx
    td = jnp.tan(delta)
    num, den = q_f - td, 1.0 + q_f * td                     # tan(alpha_f) = num / den; den > 0 <=> |alpha_f| < 90 deg
    front_ok = den > 0
    t_f = num / jnp.where(front_ok, den, 1.0)
    Fxr = rear_longitudinal_force(tau, mu, p)
    Fymax_f = mu * p.Fz_f                                   # Fxf = 0
    Fymax_r = jnp.sqrt(jnp.maximum((mu * p.Fz_r) ** 2 - p.gamma * Fxr ** 2, 1e-9))   # >= 0.22 mu Fzr (gamma < 1)
    Fyf = jnp.where(front_ok, fiala_from_tan(t_f, p.Cc_f, Fymax_f), -Fymax_f * jnp.sign(num))
    return Fyf, Fxr, fiala_from_tan(q_r, p.Cc_r, Fymax_r)


def vehicle(p: VehicleParams | None = None, **overrides) -> ControlAffineModel:
    """The 8-state highway vehicle as a ControlAffineModel (eqs. 22-25)."""
    p = dataclasses.replace(p or VehicleParams(), **overrides)

    def f(x, env):
        psi, r, beta, V, delta = x[2], x[3], x[4], x[5], x[6]
        Fyf, Fxr, Fyr = tire_forces(x, env.mu, p)
        Fxf = 0.0
        Vs = 0.5 * (V + jnp.sqrt(V * V + 4.0 * p.v0 ** 2))
        r_dot = (p.a * (Fxf * jnp.sin(delta) + Fyf * jnp.cos(delta)) - p.b * Fyr) / p.Iz
        beta_dot = (Fxf * jnp.sin(delta - beta) + Fyf * jnp.cos(delta - beta) - Fxr * jnp.sin(beta)
                    + Fyr * jnp.cos(beta)) / (p.m * Vs) - r
        V_dot = (Fxf * jnp.cos(delta - beta) - Fyf * jnp.sin(delta - beta) + Fxr * jnp.cos(beta)
                 + Fyr * jnp.sin(beta)) / p.m
        Vp = jnp.maximum(V, 0.0)       # a braking car stops; inner RK stages may see V < 0 for an instant
        return jnp.stack([Vp * jnp.cos(psi + beta), Vp * jnp.sin(psi + beta), r, r_dot, beta_dot, V_dot,
                          jnp.zeros_like(V), jnp.zeros_like(V)])

    def g(x, env):
        return jnp.zeros((8, 2), dtype=x.dtype).at[6, 0].set(1.0).at[7, 1].set(1.0)

    lo = jnp.array([-jnp.inf, -jnp.inf, -jnp.inf, -jnp.inf, -jnp.inf, 0.0, -p.delta_max, -p.tau_max])
    hi = jnp.array([jnp.inf, jnp.inf, jnp.inf, jnp.inf, jnp.inf, p.V_max, p.delta_max, p.tau_max])

    def project(x):
        return jnp.clip(x, lo.astype(x.dtype), hi.astype(x.dtype))

    model = ControlAffineModel(
        name="vehicle",
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        f=f,
        g=g,
        u_min=(-p.delta_rate_max, -p.tau_rate_max),
        u_max=(p.delta_rate_max, p.tau_rate_max),
        position_indices=(0, 1),
        velocity_indices=(5,),
        project=project,
    )
    return model
