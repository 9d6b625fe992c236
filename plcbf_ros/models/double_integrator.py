"""The planar double integrator (paper Sec. VI-A, eq. 21); its policies: policies/double_integrator.py."""
from __future__ import annotations

import jax.numpy as jnp

from .base import ControlAffineModel


def double_integrator(a_max: float = 0.5) -> ControlAffineModel:
    """Planar double integrator p_dot = v, v_dot = u, |u_i| <= a_max (paper eq. 21)."""
    if not a_max > 0:
        raise ValueError("double_integrator: a_max must be > 0")

    def f(x, env):
        return jnp.concatenate([x[2:4], jnp.zeros(2, dtype=x.dtype)])

    def g(x, env):
        return jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]).astype(x.dtype)

    return ControlAffineModel(
        name="double_integrator",
        state_names=("px", "py", "vx", "vy"),
        input_names=("ax", "ay"),
        f=f,
        g=g,
        u_min=(-a_max, -a_max),
        u_max=(a_max, a_max),
        position_indices=(0, 1),
        velocity_indices=(2, 3),
    )
