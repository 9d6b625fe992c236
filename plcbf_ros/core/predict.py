"""State-age compensation: the measured state advanced to "now" with the command the robot is holding.

A state message that is ``age`` seconds old describes the robot before it executed the last
``age`` seconds of the command it was sent. Filtering that old state certifies the wrong point: the
robot is already further along. ``make_predictor(model)`` returns one jitted function

    predict(x, u, age, mu) -> x(age),   x' = f(x) + g(x) u with u held (eq. 1), RK4 in ``substeps`` steps

that the node applies before filtering (``predict_state_to_now``), with the age bounded by the
state timeout (a stale state is a fault, never extrapolated) and u the last command published.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ..models.base import ControlAffineModel, Env
from .rollout import integrate_step

SUBSTEPS = 4


def make_predictor(model: ControlAffineModel, substeps: int = SUBSTEPS):
    """jit(predict(x (n,), u (m,), age [s], mu) -> (n,)); a non-positive age returns x unchanged."""
    if substeps < 1:
        raise ValueError("substeps: must be >= 1")

    @jax.jit
    def predict(x, u, age, mu):
        env = Env(mu=jnp.asarray(mu, x.dtype))
        h = jnp.maximum(jnp.asarray(age, x.dtype), 0.0) / substeps
        u = jnp.clip(u, jnp.asarray(model.u_min, x.dtype), jnp.asarray(model.u_max, x.dtype))

        def body(z, _):
            return integrate_step(model, lambda s, k: u, z, 0, env, h, "rk4"), None

        out, _ = jax.lax.scan(body, x, None, length=substeps)
        return out

    return predict
