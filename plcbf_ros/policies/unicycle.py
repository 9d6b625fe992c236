"""Fallback policies of the kinematic unicycle (models/unicycle.py): stop and arc."""
from __future__ import annotations

import jax.numpy as jnp

from ..core.registry import register_policy


@register_policy("stop", schema={}, models=("unicycle",))
def unicycle_stop(x, k, params, ctx):
    """pi_stop = [0, 0]: a velocity-commanded base halts within the control period."""
    return jnp.zeros(2, dtype=x.dtype)


@register_policy("arc", schema={"v": "scalar", "omega": "scalar"}, models=("unicycle",),
                 doc={"v": ("m/s", "forward speed"), "omega": ("rad/s", "turn rate (+: counter-clockwise)")})
def unicycle_arc(x, k, params, ctx):
    """A constant forward speed and turn rate (a circular arc of radius v / omega)."""
    return jnp.stack([params["v"], params["omega"]]).astype(x.dtype)
