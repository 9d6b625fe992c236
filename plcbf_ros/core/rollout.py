"""Closed-loop rollouts phi_t^pi(x) and the finite-horizon value H_T^pi(x) (paper eq. 4, 9).

H_T^pi(x) = min over the rollout samples t = 0, dt, ..., T of h(phi_t^pi(x), t) (hard min,
t = 0 included). Its gradient comes from forward-mode autodiff (``jax.jacfwd``) through the
integrator: one forward scan carries the n tangents, no reverse pass over the horizon.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import constraints
from .models import ControlAffineModel, Env
from .policies import PolicyContext
from .snapshot import Snapshot

INTEGRATORS = ("euler", "rk4")


def integrate_step(model: ControlAffineModel, u_of, x, k, env: Env, dt, integrator: str):
    """One step of x_dot = f(x) + g(x) pi(x) with the policy evaluated at every stage."""
    def xdot(z):
        return model.xdot(z, u_of(z, k), env)

    if integrator == "euler":
        x_next = x + dt * xdot(x)
    elif integrator == "rk4":
        k1 = xdot(x)
        k2 = xdot(x + 0.5 * dt * k1)
        k3 = xdot(x + 0.5 * dt * k2)
        k4 = xdot(x + dt * k3)
        x_next = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    else:
        raise ValueError(f"integrator: unknown '{integrator}' (known: {INTEGRATORS})")
    return model.project(x_next)


def rollout(model: ControlAffineModel, fn, params, x0, env: Env, ctx: PolicyContext, snapshot: Snapshot,
            cp: constraints.ConstraintParams, dt, steps: int, integrator: str, unroll: int = 1):
    """Roll out one policy.

    Returns:
      xs (steps + 1, n) states, hs (steps + 1,) constraint values, u0 (m,) the policy's input at x0.
    """
    def u_of(x, k):
        return jnp.clip(fn(x, k, params, ctx), ctx.u_min, ctx.u_max)

    def h_at(x, k):
        return constraints.h(x, k * dt, snapshot, cp, model.position_indices)

    def body(x, k):
        x_next = integrate_step(model, u_of, x, k, env, dt, integrator)
        return x_next, (x_next, h_at(x_next, k + 1))

    _, (xs, hs) = jax.lax.scan(body, x0, jnp.arange(steps), unroll=unroll)
    xs = jnp.concatenate([x0[None], xs])
    hs = jnp.concatenate([h_at(x0, 0)[None], hs])
    return xs, hs, u_of(x0, 0)


def value_and_gradient(model, fn, params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll=1):
    """H_T^pi(x0), grad_x H_T^pi(x0) (n,), the rollout xs and pi(x0).

    The gradient of the hard min is the gradient of h at the active (minimising) sample.
    """
    def value(x):
        xs, hs, u0 = rollout(model, fn, params, x, env, ctx, snapshot, cp, dt, steps, integrator, unroll)
        H = jnp.min(hs)
        return H, (H, xs, u0)

    grad, (H, xs, u0) = jax.jacfwd(value, has_aux=True)(x0)
    return H, grad, xs, u0
