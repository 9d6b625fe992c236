"""The kinematic unicycle of a velocity-commanded mobile base (what a geometry_msgs/Twist drives).

    px' = v cos(yaw),  py' = v sin(yaw),  yaw' = omega,   u = [v, omega] in [v_min, v_max] x [-omega_max, omega_max]

Control affine with f = 0 and g(x) = [[cos yaw, 0], [sin yaw, 0], [0, 1]] (paper eq. 1). The model
assumes the base tracks a velocity command within one control period (a base with slow velocity
loops needs its acceleration limits modelled instead: the double integrator's form). Its policies
(policies/unicycle.py): ``stop`` (u = 0: the base halts where it is, safe wherever it starts safe) and ``arc`` (a constant
forward speed and turn rate, e.g. swerve left / right); the generic ``nominal`` and
``constant_input`` apply too. Twist <-> u mapping: ros/twist.py and the twist_adapter node.
"""
from __future__ import annotations

import jax.numpy as jnp

from .base import ControlAffineModel


def unicycle(v_max: float = 1.0, v_min: float = -0.3, omega_max: float = 1.5) -> ControlAffineModel:
    """Kinematic unicycle with the input box [v_min, v_max] x [-omega_max, omega_max]."""
    if not v_max > 0 or not v_min <= 0 or not omega_max > 0:
        raise ValueError(f"unicycle: need v_max > 0, v_min <= 0, omega_max > 0 (got v_max={v_max}, "
                         f"v_min={v_min}, omega_max={omega_max})")

    def f(x, env):
        return jnp.zeros(3, dtype=x.dtype)

    def g(x, env):
        c, s = jnp.cos(x[2]), jnp.sin(x[2])
        z = jnp.zeros((), x.dtype)
        return jnp.stack([jnp.stack([c, z]), jnp.stack([s, z]), jnp.stack([z, jnp.ones((), x.dtype)])])

    return ControlAffineModel(
        name="unicycle",
        state_names=("px", "py", "yaw"),
        input_names=("v", "omega"),
        f=f,
        g=g,
        u_min=(float(v_min), -float(omega_max)),
        u_max=(float(v_max), float(omega_max)),
        position_indices=(0, 1),
    )
