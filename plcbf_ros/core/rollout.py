"""Closed-loop rollouts phi_t^pi(x) and the finite-horizon values H_T^pi(x) (paper eq. 4, 9).

H_T^pi(x) = min over the rollout samples t = 0, dt, ..., T of h(phi_t^pi(x), t) (hard min,
t = 0 included). All policies of a library advance inside ONE lax.scan over the horizon (each
policy type vmapped over its parameter sets), so the per-iteration cost of the scan is paid once
per step, not once per policy type. Gradients come from forward-mode autodiff (``jax.jacfwd``):
the same scan carries the n tangents, with no reverse pass over the horizon.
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


def library_rollout(model: ControlAffineModel, groups, group_params, x0, env: Env, ctx: PolicyContext,
                    snapshot: Snapshot, cp: constraints.ConstraintParams, dt, steps: int, integrator: str,
                    unroll: int = 1, t_offset=0.0):
    """Roll out every policy of a library from x0.

    ``t_offset`` shifts the snapshot clock: sample k sees the obstacles at time t_offset + k dt
    (differentiating with respect to it gives dH/dt for moving obstacles).

    Args:
      groups: static tuple of PolicyGroup (one function per policy type).
      group_params: per group, a dict of stacked parameter arrays (G_i, ...).
    Returns:
      per group: xs (G_i, steps + 1, n), hs (G_i, steps + 1), u0 (G_i, m) = pi(x0).
    """
    def u_fn(fn):
        def u_of(x, k, p):
            return jnp.clip(fn(x, k, p, ctx), ctx.u_min, ctx.u_max)
        return u_of

    u_ofs = [u_fn(g.fn) for g in groups]

    def h_at(x, k):
        return constraints.h(x, t_offset + k * dt, snapshot, cp, model.position_indices)

    def advance(u_of, p, x, k):
        x_next = integrate_step(model, lambda z, kk: u_of(z, kk, p), x, k, env, dt, integrator)
        return x_next, h_at(x_next, k + 1)

    def body(carry, k):
        out = tuple(jax.vmap(lambda p, x, u_of=u_of: advance(u_of, p, x, k))(p, xs)
                    for u_of, p, xs in zip(u_ofs, group_params, carry))
        nxt = tuple(o[0] for o in out)
        return nxt, (nxt, tuple(o[1] for o in out))

    init = tuple(jnp.broadcast_to(x0, (p["_index"].shape[0],) + x0.shape) for p in group_params)
    _, (traj, hs) = jax.lax.scan(body, init, jnp.arange(steps), unroll=unroll)
    h0 = h_at(x0, 0)
    out = []
    for gi, (u_of, p) in enumerate(zip(u_ofs, group_params)):
        xs = jnp.concatenate([init[gi][None], traj[gi]]).swapaxes(0, 1)            # (G, N+1, n)
        hh = jnp.concatenate([jnp.broadcast_to(h0, (1, init[gi].shape[0])), hs[gi]]).T  # (G, N+1)
        u0 = jax.vmap(lambda pp: u_of(x0, 0, pp))(p)
        out.append((xs, hh, u0))
    return out


def library_values(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll=1,
                   t_offset=0.0):
    """H_T of every policy, in concatenated group order, with rollouts and pi(x0) as auxiliaries."""
    parts = library_rollout(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                            t_offset)
    H = jnp.concatenate([jnp.min(hh, axis=1) for _, hh, _ in parts])
    xs = jnp.concatenate([x for x, _, _ in parts])
    u0 = jnp.concatenate([u for _, _, u in parts])
    return H, (H, xs, u0)


def library_values_and_gradients(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                                 unroll=1):
    """H (P,), grad_x H (P, n), dH/dt (P,), rollouts (P, N+1, n), pi(x0) (P, m), in group order.

    With moving obstacles H_T depends on time as well as on x: an obstacle predicted at
    p_o + v_o (t + tau) moves closer as t advances even if the robot stands still, so the CBF
    condition needs dH/dt = grad_x H . x_dot + dH/dt|_x. The explicit time derivative comes from
    the same forward-mode pass (one extra tangent, the snapshot clock offset). The gradient of the
    hard min is the gradient of h at the active (minimising) sample.
    """
    n = x0.shape[0]

    def value(z):
        return library_values(model, groups, group_params, z[:n], env, ctx, snapshot, cp, dt, steps, integrator,
                              unroll, t_offset=z[n])

    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])
    grad, (H, xs, u0) = jax.jacfwd(value, has_aux=True)(z0)
    return H, grad[:, :n], grad[:, n], xs, u0


def value_and_gradient(model, fn, params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll=1):
    """Single-policy convenience: H_T^pi(x0), grad_x (n,), rollout (N+1, n), pi(x0) (m,).

    ``params`` is one policy's parameter dict (unstacked).
    """
    from .policies import PolicyGroup

    group = PolicyGroup("single", fn, (0,))
    stacked = {k: jnp.asarray(v)[None] for k, v in params.items()}
    stacked.setdefault("_index", jnp.zeros(1, dtype=jnp.int32))
    H, grad, _, xs, u0 = library_values_and_gradients(model, (group,), (stacked,), x0, env, ctx, snapshot, cp, dt,
                                                      steps, integrator, unroll)
    return H[0], grad[0], xs[0], u0[0]
