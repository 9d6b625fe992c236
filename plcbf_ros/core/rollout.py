"""Closed-loop rollouts phi_t^pi(x) and the finite-horizon values H_T^pi(x) (paper eq. 4, 9).

H_T^pi(x) = min over the rollout samples t = 0, dt, ..., T of h(phi_t^pi(x), t) (hard min,
t = 0 included), kept as a running minimum in the scan carry. All policies of a library advance
inside ONE lax.scan over the horizon (one vmapped computation per policy group: one dispatching
group for small libraries, one per type for large ones), so the per-iteration cost of the scan is
paid once.

Derivatives: the continuous-time Lie derivatives use forward mode with the tangent directions folded
into an explicit batch of start states inside the scan body (B copies of x0, one tangent each) rather
than a vmap over jvp(scan): measured 1.7x faster for the 8-state vehicle (XLA keeps one fused batched
body). The sampled condition's input derivatives (library_values_and_step_derivatives) default to
tangent_layout 'forward': the scan carries only the dynamics, the policies and the m input
sensitivities, and h is evaluated for all samples after it (constraints.h_on_samples), differentiated
at the minimising sample only. With 'forward', a policy group larger than the chunk size (policy_chunk)
is rolled out in chunks one after another (by_chunks: the scan's working set stays in the core's cache),
and precision 'float32' runs the rollout in float32 in a frame centred on the robot (recentre).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from . import constraints
from ..models.base import ControlAffineModel, Env
from .registry import PolicyContext
from .snapshot import Snapshot

INTEGRATORS = ("euler", "rk2", "rk4", "exact")
PRECISIONS = ("float64", "float32")


def integrate_step(model: ControlAffineModel, u_of, x, k, env: Env, dt, integrator: str, zoh: bool = True):
    """One step of x_dot = f(x) + g(x) pi(x).

    zoh=True: the policy is sampled once at the step start and held over dt (what the sampled
    closed loop does: the robot holds each command for one control period). zoh=False: the
    policy is evaluated at every integrator stage (continuous-time feedback).
    integrator 'exact' (linear models, zoh only): x_next = Ad x + Bd u with the zero-order-hold
    matrices of (A, B) (models.base.zoh_matrices), exact for the held input.
    """
    u_held = u_of(x, k) if zoh else None
    if integrator == "exact":
        if model.linear is None or not zoh:
            raise ValueError("integrator: 'exact' needs a linear model and policy_hold 'zoh'")
        from ..models.base import zoh_matrices

        Ad, Bd = zoh_matrices(model.linear[0], model.linear[1], dt)
        return model.project(jnp.asarray(Ad, x.dtype) @ x + jnp.asarray(Bd, x.dtype) @ u_held)

    def xdot(z):
        return model.xdot(z, u_held if zoh else u_of(z, k), env)

    if integrator == "euler":
        x_next = x + dt * xdot(x)
    elif integrator == "rk2":                     # explicit midpoint
        x_next = x + dt * xdot(x + 0.5 * dt * xdot(x))
    elif integrator == "rk4":
        k1 = xdot(x)
        k2 = xdot(x + 0.5 * dt * k1)
        k3 = xdot(x + 0.5 * dt * k2)
        k4 = xdot(x + dt * k3)
        x_next = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    else:
        raise ValueError(f"integrator: unknown '{integrator}' (known: {INTEGRATORS})")
    return model.project(x_next)


def clipped_policy(g, ctx: PolicyContext):
    """u_of(x, k, p, s) -> (pi(x) clipped to the input box, s_next) of a policy group; memoryless groups
    pass their (empty) memory s through."""
    if g.stateful:
        def u_of(x, k, p, s):
            u, s_next = g.fn(x, k, p, ctx, s)
            return jnp.clip(u, ctx.u_min, ctx.u_max), s_next
    else:
        def u_of(x, k, p, s):
            return jnp.clip(g.fn(x, k, p, ctx), ctx.u_min, ctx.u_max), s
    return u_of


def batched_values(model: ControlAffineModel, groups, group_params, Z, env: Env, ctx: PolicyContext,
                   snapshot: Snapshot, cp: constraints.ConstraintParams, dt, steps: int, integrator: str,
                   unroll: int = 1, zoh: bool = True, V=None, fixed_rows=None, per_policy_v: bool = False,
                   origin=None):
    """H_T of every policy from each of B start points.

    Args:
      Z: (B, n + 1) start states with a snapshot-clock offset in the last column (sample k sees the
        obstacles at time offset + k dt; differentiating with respect to it gives dH/dt).
      groups / group_params: static PolicyGroups and their stacked parameter dicts.
      V: optional (B, m) offsets added to the input held over the FIRST step (u_0 = pi(x_0) + v).
        With V the rollout runs steps + 1 steps and also returns the value one control period later,
        H_next = min over samples 1 .. steps + 1 (the sampled-data condition, eq. 11 over one held step).
      fixed_rows: optional (B,) bools: those start points hold V itself (not pi(x_0) + V) over the
        first step, the same input for every policy.
      per_policy_v: V is a tuple with one (G, B, m) array per group (an offset per policy and start
        point) instead of one (B, m) array shared by all policies (reverse-mode derivatives per policy).
      origin: optional (d,) position the snapshot was taken from (the sensing frontier's centre, never
        differentiated); default each start point's own position.
    Returns:
      H (P, B) in concatenated group order (with V: the pair (H, H_next)), and as auxiliaries the
      rollouts from Z[0], xs (P, steps + 1, n), and pi(Z[0]) (P, m).
    """
    n = Z.shape[1] - 1
    X0, T0 = Z[:, :n], Z[:, n]
    shifted = V is not None
    n_iter = steps + 1 if shifted else steps

    u_ofs = [clipped_policy(g, ctx) for g in groups]

    # The sensing frontier (cp.frontier) is measured from each start point's position (where the
    # snapshot was taken; not differentiated) and covers rollout samples within its window tau: for H the
    # samples k dt <= tau, for H_next (the rollout from x_1) the samples (k - 1) dt <= tau.
    O = jax.lax.stop_gradient(X0[:, jnp.asarray(model.position_indices)] if origin is None else
                              jnp.broadcast_to(jnp.asarray(origin, X0.dtype), (X0.shape[0], len(model.position_indices))))
    cp_world = cp._replace(frontier=None)

    def h_at(x, k, t0, o):
        return constraints.h(x, t0 + k * dt, snapshot, cp_world, model.position_indices)

    def hf_at(x, k, t0, o):
        return constraints.frontier_value(x[jnp.asarray(model.position_indices)], t0 + k * dt, o, cp)

    def advance(u_of, p, x, k, v, fixed, s):
        """One step; the policy memory s advances once per step, from the state at the step start."""
        s_next = u_of(x, k, p, s)[1]
        if v is None:
            return integrate_step(model, lambda z, kk: u_of(z, kk, p, s)[0], x, k, env, dt, integrator, zoh), s_next
        off = jnp.where(k == 0, v, jnp.zeros_like(v))

        def u_first(z, kk):
            u = u_of(z, kk, p, s)[0]
            # fixed rows hold v itself over the first step (the same input for every policy)
            return jnp.where((k == 0) & fixed, v, u + off)
        return integrate_step(model, u_first, x, k, env, dt, integrator, zoh), s_next

    frontier = cp.frontier is not None
    h_start = jax.vmap(lambda x, t0, o: h_at(x, 0, t0, o))(X0, T0, O)         # (B,)
    if frontier:
        h_start = jnp.minimum(h_start, jax.vmap(lambda x, t0, o: hf_at(x, 0, t0, o))(X0, T0, O))
    if per_policy_v:
        Vgs = tuple(V)
    else:
        Vb = V if shifted else jnp.zeros((Z.shape[0], 0), Z.dtype)
        Vgs = (Vb,) * len(groups)
    Fb = jnp.zeros(Z.shape[0], bool) if fixed_rows is None else fixed_rows

    def body(carry, k):
        new = []
        for u_of, p, (X, m, mn, S), Vg in zip(u_ofs, group_params, carry, Vgs):
            def adv_b(pp, xb, sb, vb, u_of=u_of):
                return jax.vmap(lambda x, v, fx, s: advance(u_of, pp, x, k, v if shifted else None, fx, s))(
                    xb, vb, Fb, sb)
            Xn, Sn = jax.vmap(adv_b, in_axes=(0, 0, 0, 0 if per_policy_v else None))(p, X, S, Vg)
            hn = jax.vmap(lambda xb: jax.vmap(lambda x, t0, o: h_at(x, k + 1, t0, o))(xb, T0, O))(Xn)
            hn_next = hn
            if frontier:
                hf = jax.vmap(lambda xb: jax.vmap(lambda x, t0, o: hf_at(x, k + 1, t0, o))(xb, T0, O))(Xn)
                hn_next = jnp.minimum(hn, jnp.where(constraints.in_window(k * dt, cp), hf, constraints.FAR))
                hn = jnp.minimum(hn, jnp.where(constraints.in_window((k + 1) * dt, cp), hf, constraints.FAR))
            m_new = jnp.where(k + 1 <= steps, jnp.minimum(m, hn), m) if shifted else jnp.minimum(m, hn)
            new.append((Xn, m_new, jnp.minimum(mn, hn_next) if shifted else None, Sn))
        return tuple(new), tuple(X[:, 0] for X, _, _, _ in new)

    init = []
    for g, p in zip(groups, group_params):
        G = p["_index"].shape[0]
        h0 = jnp.broadcast_to(h_start[None], (G, Z.shape[0]))
        S0 = (jnp.broadcast_to(jax.vmap(lambda pp: g.init_state(pp, ctx))(p)[:, None], (G, Z.shape[0]))
              if g.stateful else None)     # memoryless: no carry (None is an empty pytree for vmap/scan)
        init.append((jnp.broadcast_to(X0[None], (G,) + X0.shape), h0, jnp.full_like(h0, jnp.inf) if shifted else None,
                     S0))
    final, traj = jax.lax.scan(body, tuple(init), jnp.arange(n_iter), unroll=unroll)
    H = jnp.concatenate([m for _, m, _, _ in final])
    xs = jnp.concatenate([jnp.concatenate([X[:, 0][None], tr]).swapaxes(0, 1) for (X, _, _, _), tr in zip(init, traj)])
    xs = xs[:, :steps + 1]
    u0 = jnp.concatenate([jax.vmap(lambda pp, s, u_of=u_of: u_of(X0[0], 0, pp, s)[0])(p, None if S0 is None else S0[:, 0])
                          for u_of, p, (_, _, _, S0) in zip(u_ofs, group_params, init)])
    if shifted:
        return (H, jnp.concatenate([mn for _, _, mn, _ in final])), (xs, u0)
    return H, (xs, u0)


def _tangent_pass(model, groups, group_params, x0, dirs, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                  zoh=True):
    """H (P,) at x0 and its directional derivatives along each row of dirs (D, n + 1) -> (P, D)."""
    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])
    Z = jnp.broadcast_to(z0, (dirs.shape[0], z0.shape[0]))

    def values(Zb):
        return batched_values(model, groups, group_params, Zb, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                              zoh)

    H, dH, (xs, u0) = jax.jvp(values, (Z,), (dirs,), has_aux=True)
    return H[:, 0], dH, xs, u0


def library_values_and_lie_derivatives(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps,
                                       integrator, unroll=1, zoh=True):
    """H (P,), L_g H (P, m), L_f H + dH/dt (P,), rollouts (P, N+1, n), pi(x0) (P, m).

    The CBF constraint (eq. 11) uses grad H only through g(x)^T grad H (m numbers) and
    grad H . f(x) + dH/dt (one number; dH/dt is the explicit time dependence through moving
    obstacles): m + 1 directional derivatives, directions (g_j, 0) and (f, 1) in (x, t).
    """
    G = model.g(x0, env)
    f = model.f(x0, env)
    dirs = jnp.concatenate([jnp.concatenate([G.T, jnp.zeros((G.shape[1], 1), x0.dtype)], axis=1),
                            jnp.concatenate([f, jnp.ones(1, x0.dtype)])[None]])       # (m + 1, n + 1)
    H, dH, xs, u0 = _tangent_pass(model, groups, group_params, x0, dirs, env, ctx, snapshot, cp, dt, steps,
                                  integrator, unroll, zoh)
    return H, dH[:, :-1], dH[:, -1], xs, u0


def library_values_and_step_derivatives(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps,
                                        integrator, unroll=1, zoh=True, u_check=None, tangent_layout="rows",
                                        precision="float64", chunk=0, positions_only=False):
    """The sampled-data form of eq. 11: values now and one held control period later.

    With x_1(u) = x_0 advanced over dt with u held and the policy from x_1 on,
      H (P,)       = min_{k=0..N} h(x_k^pi, k dt)            (H_T at x_0),
      H_next (P,)  = min_{k=1..N+1} h(x_k(u_pi), k dt)       (H_T at x_1 when u_0 = pi(x_0)),
      dH_next (P, m) = d H_next / d u_0 at u_0 = pi(x_0)     (m forward tangents on the held input),
    plus rollouts (P, N+1, n) and pi(x_0) (P, m). H_next(u) ~ H_next + dH_next (u - pi(x_0)) is
    exact in the held step, including the moving-obstacle time shift, where the continuous-time
    Lie derivatives are first-order in dt.

    u_check: optional (m,) input (the nominal command): one more start point holds it over the first
    step for every policy and H_next(u_check) (P,) is returned as a sixth value (no tangent).

    tangent_layout: 'rows' carries the m tangents as m copies of the start point, one tangent each
    (one fused batch: fastest for small libraries, where the scan's per-step overhead dominates);
    'vmap' runs one primal rollout (plus the u_check one) and vmaps the m tangents over it, so the
    constraint terms are evaluated for 2 start points instead of m + 1; 'reverse' runs the same 2
    start points and one backward pass with a first-step offset per policy; 'forward' (the default
    of FilterSpec's 'auto') carries the input sensitivities forward with the rollout and evaluates h
    after the scan (_step_derivatives_forward): the fastest at every library size measured
    (bench/filter_step.py; docs/benchmarks.md). Same values; at an exact tie between rollout samples
    'forward' differentiates the earliest, the others average the tied samples' tangents.

    precision: 'float64' (the values above to rounding) or 'float32' ('forward' only; _forward_float32):
    the rollout, its sensitivities and h in float32, in a frame centred on x0's position where the model
    is translation-invariant; the outputs are float64 (pi(x_0) recomputed in it), to float32 accuracy.

    chunk ('forward' only; by_chunks): a policy group of more than chunk policies is rolled out chunk
    policies at a time, the chunks one after another (0: every policy in one scan). The same values.
    positions_only ('forward' only): where h reads the positions alone (no state bounds), the scan keeps
    only the rollouts' positions and the rollouts returned are (P, N + 1, d) positions; the same values.
    """
    m = model.m
    check = u_check is not None
    if tangent_layout == "reverse":
        return _step_derivatives_reverse(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps,
                                         integrator, unroll, zoh, u_check)
    if precision not in PRECISIONS:
        raise ValueError(f"precision: unknown '{precision}' (known: {list(PRECISIONS)})")
    if precision == "float32":
        if tangent_layout != "forward":
            raise ValueError("precision: 'float32' needs tangent_layout 'forward'")
        return _forward_float32(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                                unroll, zoh, u_check, chunk, positions_only)
    if tangent_layout == "forward":
        return by_chunks(lambda gs, ps: _step_derivatives_forward(model, gs, ps, x0, env, ctx, snapshot, cp, dt, steps,
                                                                  integrator, unroll, zoh, u_check,
                                                                  positions_only),
                         groups, group_params, chunk)
    if tangent_layout == "vmap":
        return _step_derivatives_vmapped(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps,
                                         integrator, unroll, zoh, u_check)
    B = m + 1 if check else m
    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])
    Z = jnp.broadcast_to(z0, (B, z0.shape[0]))
    V = jnp.zeros((B, m), dtype=x0.dtype)
    tangents = jnp.eye(B, m, dtype=x0.dtype)
    fixed = None
    if check:
        V = V.at[m].set(u_check)
        fixed = jnp.arange(B) == m

    def values(Vb):
        return batched_values(model, groups, group_params, Z, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                              zoh, V=Vb, fixed_rows=fixed)

    (H, Hn), (dH, dHn), (xs, u0) = jax.jvp(values, (V,), (tangents,), has_aux=True)
    if check:
        return H[:, 0], Hn[:, 0], dHn[:, :m], xs, u0, Hn[:, m]
    return H[:, 0], Hn[:, 0], dHn, xs, u0


def _step_derivatives_vmapped(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                              unroll, zoh, u_check):
    """library_values_and_step_derivatives with tangent_layout 'vmap' (same outputs)."""
    m = model.m
    check = u_check is not None
    B = 2 if check else 1
    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])
    Z = jnp.broadcast_to(z0, (B, z0.shape[0]))
    V = jnp.zeros((B, m), dtype=x0.dtype)
    fixed = None
    if check:
        V = V.at[1].set(u_check)
        fixed = jnp.arange(B) == 1

    def values(Vb):
        return batched_values(model, groups, group_params, Z, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                              zoh, V=Vb, fixed_rows=fixed)

    tangents = jnp.zeros((m, B, m), x0.dtype).at[:, 0, :].set(jnp.eye(m, dtype=x0.dtype))   # row 0 only

    def one(tv):
        return jax.jvp(values, (V,), (tv,), has_aux=True)

    (H, Hn), (_, dHn), (xs, u0) = jax.vmap(one, out_axes=((None, None), (0, 0), (None, None)))(tangents)
    dHn = dHn[:, :, 0].T                                                   # (P, m)
    if check:
        return H[:, 0], Hn[:, 0], dHn, xs, u0, Hn[:, 1]
    return H[:, 0], Hn[:, 0], dHn, xs, u0


def _step_derivatives_reverse(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                              unroll, zoh, u_check):
    """library_values_and_step_derivatives with tangent_layout 'reverse' (same outputs): one primal
    rollout (plus the u_check one) and one backward pass. Each policy gets its own first-step offset, so
    the gradient of sum_i H_next,i with respect to the offsets is dH_next,i / du_0 for every policy at
    once (H_next,i depends on policy i's offset only)."""
    m = model.m
    check = u_check is not None
    B = 2 if check else 1
    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])
    Z = jnp.broadcast_to(z0, (B, z0.shape[0]))
    fixed = (jnp.arange(B) == 1) if check else None
    V0 = []
    for p in group_params:
        v = jnp.zeros((p["_index"].shape[0], B, m), x0.dtype)
        V0.append(v.at[:, 1, :].set(u_check) if check else v)

    def total(Vs):
        (H, Hn), aux = batched_values(model, groups, group_params, Z, env, ctx, snapshot, cp, dt, steps, integrator,
                                      unroll, zoh, V=Vs, fixed_rows=fixed, per_policy_v=True)
        return jnp.sum(Hn[:, 0]), (H, Hn, aux)

    grads, (H, Hn, (xs, u0)) = jax.grad(total, has_aux=True)(tuple(V0))
    dHn = jnp.concatenate([g[:, 0, :] for g in grads])                    # (P, m), concatenated group order
    if check:
        return H[:, 0], Hn[:, 0], dHn, xs, u0, Hn[:, 1]
    return H[:, 0], Hn[:, 0], dHn, xs, u0


def samples_after_scan(model, X, ks, dt, snapshot, cp, origin, rows_are_positions: bool = False):
    """(for H, for H_next) values of every rollout sample X (S, B, n) (or (S, B, d) positions) at the
    sample indices ks (S,) in one vectorised evaluation (constraints.h_on_samples): the world terms at
    time k dt, and with a sensing frontier min(., h_F) inside its window, measured from the rollout's own
    start (k dt for H, (k - 1) dt for H_next: the rollout from x_1). origin: the frontier's centre (d,)."""
    idx = tuple(range(len(model.position_indices))) if rows_are_positions else model.position_indices
    hw = constraints.h_on_samples(X, ks * dt, snapshot, cp._replace(frontier=None), idx)
    if cp.frontier is None:
        return hw, hw
    hf = constraints.frontier_value(X[..., jnp.asarray(idx)], (ks * dt)[:, None], origin, cp)
    win_h = constraints.in_window(ks * dt, cp)[:, None]
    win_n = constraints.in_window((ks - 1) * dt, cp)[:, None]
    return (jnp.minimum(hw, jnp.where(win_h, hf, constraints.FAR)),
            jnp.minimum(hw, jnp.where(win_n, hf, constraints.FAR)))


def held_input_next_values(model, groups, group_params, x0, U, env, ctx, snapshot, cp, dt, steps, integrator,
                           unroll=1, zoh=True):
    """H_next (P, C) for each candidate first input U[c] (C, m) held over the first step and each policy
    from x_1 on: min over samples 1 .. N + 1 of h (the H_next of batched_values with fixed rows), with the
    scan carrying the dynamics and the policies only and h evaluated after it (samples_after_scan)."""
    n = x0.shape[0]
    C = U.shape[0]
    pos = jnp.asarray(model.position_indices)
    origin = jax.lax.stop_gradient(x0[pos])
    keep_rows = pos if cp.state_lower is None else jnp.arange(n)

    u_ofs = [clipped_policy(g, ctx) for g in groups]

    def body(carry, k):
        new, out = [], []
        for u_of, p, (X, S) in zip(u_ofs, group_params, carry):
            def one(pp, x, s, u_c, u_of=u_of):
                """One start point: the memory advances from the state at the step start."""
                s_next = u_of(x, k, pp, s)[1]
                x_next = integrate_step(model, lambda z, kk: jnp.where(k == 0, u_c, u_of(z, kk, pp, s)[0]), x, k,
                                        env, dt, integrator, zoh)
                return x_next, s_next
            Xn, Sn = jax.vmap(lambda pp, xb, sb: jax.vmap(lambda x, sc, u_c: one(pp, x, sc, u_c))(xb, sb, U))(p, X, S)
            new.append((Xn, Sn))
            out.append(Xn[..., keep_rows])
        return tuple(new), tuple(out)

    init = []
    for g, p in zip(groups, group_params):
        G = p["_index"].shape[0]
        S0 = (jnp.broadcast_to(jax.vmap(lambda pp: g.init_state(pp, ctx))(p)[:, None], (G, C)) if g.stateful
              else None)
        init.append((jnp.broadcast_to(x0, (G, C, n)), S0))
    _, traj = jax.lax.scan(body, tuple(init), jnp.arange(steps + 1), unroll=unroll)
    Xs = jnp.concatenate(traj, axis=1)                                     # (N + 1, P, C, r)
    S_, P_ = Xs.shape[0], Xs.shape[1]
    flat = Xs.reshape(S_, P_ * C, Xs.shape[-1])
    hN = samples_after_scan(model, flat, jnp.arange(1, steps + 2), dt, snapshot, cp, origin,
                            cp.state_lower is None)[1]
    return jnp.min(hN, axis=0).reshape(P_, C)


def _step_derivatives_forward(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                              unroll, zoh, u_check, positions_only=False):
    """library_values_and_step_derivatives with tangent_layout 'forward' (same outputs): the input
    sensitivities are propagated forward with the rollout and h is evaluated after the scan.

    With u_0 = pi(x_0) + v held over the first step and the policy from x_1 on, the sensitivity of the
    rollout to v, Phi_k = dx_k / dv (n, m), obeys Phi_1 = dF/du (the held input's effect over one step)
    and Phi_{k+1} = dF/dx Phi_k (the closed-loop step map x -> F(x, pi(x)) linearised along the rollout:
    for the exact ZOH of a linear model, Ad + Bd dpi/dx), carried in the scan by a forward tangent of the
    step with the m columns of Phi. The hard min H_next = min_{k=1..N+1} h(x_k, k dt) is then differentiated
    at its minimising sample k* only: dH_next/dv = dh/dx(x_k*) Phi_k*, with the same one-term rule as
    constraints.h (at an exact tie between samples the earliest is used). The scan body holds the
    dynamics and the policies alone; every h(x_k, k dt) of the 2 start points (the policy's own first
    input, the held u_check) is one vectorised evaluation of (N + 1) x P x 2 samples after it. Without
    state bounds only the position rows of Phi are kept (h reads the positions only), and with
    positions_only only the position rows of the rollouts too (returned as (P, N + 1, d))."""
    m = model.m
    n = x0.shape[0]
    check = u_check is not None
    pos = jnp.asarray(model.position_indices)
    keep_rows = pos if cp.state_lower is None else jnp.arange(n)
    rows_only = positions_only and cp.state_lower is None          # the scan stores positions only
    origin = jax.lax.stop_gradient(x0[pos])
    cp_world = cp._replace(frontier=None)
    u_chk = jnp.zeros(m, x0.dtype) if u_check is None else u_check
    eye = jnp.eye(m, dtype=x0.dtype)

    u_ofs = [clipped_policy(g, ctx) for g in groups]

    def advance(u_of, p, x, k, s, v, fixed):
        """x_{k+1} (the first step holds pi(x_0) + v, or v itself for the fixed u_check row)."""
        def u_held(z, kk):
            u = u_of(z, kk, p, s)[0]
            return jnp.where(k == 0, jnp.where(fixed, v, u + v), u)
        return integrate_step(model, u_held, x, k, env, dt, integrator, zoh)

    def body(carry, k):
        new, out = [], []
        for u_of, p, (X, Xc, S, Phi) in zip(u_ofs, group_params, carry):
            def one(pp, x, xc, s, ph, u_of=u_of):
                s_next = u_of(x, k, pp, s)[1]
                zero_v = jnp.zeros(m, x.dtype)

                def F(z, v):
                    return advance(u_of, pp, z, k, s, v, False)

                def tangent(col_x, col_v):
                    return jax.jvp(F, (x, zero_v), (col_x, col_v))
                x_next, phi_next = jax.vmap(tangent, in_axes=(1, 1), out_axes=(None, 1))(
                    ph, jnp.where(k == 0, eye, jnp.zeros_like(eye)))
                xc_next = advance(u_of, pp, xc, k, s, u_chk, True) if check else xc
                return x_next, xc_next, s_next, phi_next
            Xn, Xcn, Sn, Phin = jax.vmap(one)(p, X, Xc, S, Phi)
            new.append((Xn, Xcn, Sn, Phin))
            out.append((Xn[:, keep_rows] if rows_only else Xn, Xcn[:, keep_rows] if check else None,
                        Phin[:, keep_rows, :]))
        return tuple(new), tuple(out)

    init = []
    for g, p in zip(groups, group_params):
        G = p["_index"].shape[0]
        S0 = jax.vmap(lambda pp: g.init_state(pp, ctx))(p) if g.stateful else None
        Xg = jnp.broadcast_to(x0, (G, n))
        init.append((Xg, Xg, S0, jnp.zeros((G, n, m), x0.dtype)))
    _, traj = jax.lax.scan(body, tuple(init), jnp.arange(steps + 1), unroll=unroll)
    Xs = jnp.concatenate([t[0] for t in traj], axis=1)                     # (N + 1, P, n or d): samples 1 .. N + 1
    Phis = jnp.concatenate([t[2] for t in traj], axis=1)                   # (N + 1, P, r, m)
    ks = jnp.arange(1, steps + 2)

    def h_world(x, k):
        return constraints.h(x, k * dt, snapshot, cp_world, model.position_indices)

    def h_frontier(x, k):
        return constraints.frontier_value(x[pos], k * dt, origin, cp)

    def sample_values(x, k):
        """(value for H: frontier window on k dt, value for H_next: window on (k - 1) dt) of sample k."""
        hw = h_world(x, k)
        if cp.frontier is None:
            return hw, hw
        hf = h_frontier(x, k)
        return (jnp.minimum(hw, jnp.where(constraints.in_window(k * dt, cp), hf, constraints.FAR)),
                jnp.minimum(hw, jnp.where(constraints.in_window((k - 1) * dt, cp), hf, constraints.FAR)))

    def all_sample_values(X, rows_are_positions):
        return samples_after_scan(model, X, ks, dt, snapshot, cp, origin, rows_are_positions)

    def expand(xr):
        """A kept-rows state back to (n,) (zeros elsewhere: h reads no other entry)."""
        return xr if cp.state_lower is not None else jnp.zeros(n, xr.dtype).at[pos].set(xr)

    hH, hN = all_sample_values(Xs, rows_only)                                 # (N + 1, P) each
    h0 = h_world(x0, 0)
    if cp.frontier is not None:
        h0 = jnp.minimum(h0, h_frontier(x0, 0))
    H = jnp.minimum(h0, jnp.min(hH[:steps], axis=0))
    Hn = jnp.min(hN, axis=0)
    kstar = jnp.argmin(hN, axis=0)                                         # (P,)
    P = kstar.shape[0]
    x_star = Xs[kstar, jnp.arange(P)]
    if rows_only:
        x_star = jax.vmap(expand)(x_star)
    phi_star = Phis[kstar, jnp.arange(P)]                                  # (P, r, m)

    def grad_at(x, k, ph):
        def hn_of(z):
            return sample_values(z, k)[1]
        return jax.vmap(lambda col: jax.jvp(hn_of, (x,), (expand(col) if cp.state_lower is None else col,))[1],
                        in_axes=1)(ph)
    dHn = jax.vmap(grad_at)(x_star, ks[kstar], phi_star)                  # (P, m)
    start = x0[pos] if rows_only else x0
    xs = jnp.concatenate([start[None, None].repeat(P, axis=1), Xs[:steps]]).swapaxes(0, 1)   # (P, N + 1, n or d)
    u0 = jnp.concatenate([jax.vmap(lambda pp, s, u_of=u_of: u_of(x0, 0, pp, s)[0])(p, S0)
                          for u_of, p, (_, _, S0, _) in zip(u_ofs, group_params, init)])
    if not check:
        return H, Hn, dHn, xs, u0
    Xc = jnp.concatenate([t[1] for t in traj], axis=1)                     # (N + 1, P, r)
    Hc = jnp.min(all_sample_values(Xc, cp.state_lower is None)[1], axis=0)
    return H, Hn, dHn, xs, u0, Hc


def recentre(model, x0, snapshot: Snapshot, cp: constraints.ConstraintParams, ctx: PolicyContext):
    """(x0 - s, snapshot, cp, ctx) of the world translated by -s, s = x0's position coordinates (the
    start at the origin): obstacle centres, walls (obstacle_box), half-plane offsets, state bounds and
    the nominal path move with it, so every difference the constraints and the policies read is the
    same. Only for model.translation_invariant (otherwise nothing moves); returns s (n,) too."""
    pos = jnp.asarray(model.position_indices)
    d = len(model.position_indices)
    if not model.translation_invariant:
        return x0, snapshot, cp, ctx, jnp.zeros_like(x0)
    sp = x0[pos]
    s = jnp.zeros_like(x0).at[pos].set(sp)
    obstacles = jnp.asarray(snapshot.obstacles)
    snapshot = snapshot._replace(obstacles=obstacles.at[:, :d].add(-sp.astype(obstacles.dtype)))
    hp = jnp.asarray(cp.halfplanes)
    cp = cp._replace(halfplanes=hp.at[:, 3].add(-(hp[:, :d] @ sp)))
    if cp.obstacle_box is not None:
        cp = cp._replace(obstacle_box=cp.obstacle_box - jnp.repeat(sp[:2], 2))
    if cp.state_lower is not None:
        cp = cp._replace(state_lower=cp.state_lower - s, state_upper=cp.state_upper - s)
    if ctx.path is not None:
        ctx = ctx._replace(path=ctx.path - sp[:ctx.path.shape[-1]])
    return x0 - s, snapshot, cp, ctx, s


def _as_dtype(tree, dtype):
    return jax.tree_util.tree_map(
        lambda a: a.astype(dtype) if hasattr(a, "dtype") and jnp.issubdtype(a.dtype, jnp.floating) else a, tree)


def by_chunks(run, groups, group_params, chunk: int):
    """run(groups, group_params) -> a tuple of (P, ...) arrays in concatenated group order, with every group
    of more than ``chunk`` policies split into chunks of ``chunk`` policies (the last padded with copies of
    its final policy, dropped again) that run one after another (lax.map: one compiled copy); the groups
    of at most ``chunk`` run together as before. Per policy the arithmetic is the same; what changes is
    the working set of each scan step, which for 1024 quadrotor policies (states, m tangents, the u_check
    start point: ~0.6 MB in float64) leaves the core's cache (0: no chunks)."""
    sizes = [int(p["_index"].shape[0]) for p in group_params]
    if not chunk or max(sizes) <= chunk:
        return run(groups, group_params)
    parts = {}
    small = [i for i, G in enumerate(sizes) if G <= chunk]
    if small:
        out = run(tuple(groups[i] for i in small), tuple(group_params[i] for i in small))
        start = 0
        for i in small:
            parts[i] = tuple(o[start:start + sizes[i]] for o in out)
            start += sizes[i]
    for i, G in enumerate(sizes):
        if G <= chunk:
            continue
        n = -(-G // chunk)

        def split(a, G=G, n=n):
            a = jnp.asarray(a)
            if n * chunk > G:
                a = jnp.concatenate([a, jnp.repeat(a[-1:], n * chunk - G, axis=0)])
            return a.reshape((n, chunk) + a.shape[1:])
        out = jax.lax.map(lambda p, g=groups[i]: run((g,), (p,)), jax.tree_util.tree_map(split, group_params[i]))
        parts[i] = tuple(o.reshape((n * chunk,) + o.shape[2:])[:G] for o in out)
    return tuple(jnp.concatenate([parts[i][j] for i in range(len(sizes))]) for j in range(len(parts[0])))


def _forward_float32(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll, zoh,
                     u_check, chunk=0, positions_only=False):
    """_step_derivatives_forward in float32 (library_values_and_step_derivatives, precision 'float32'):
    the world recentred on x0's position (recentre), every input cast to float32, the outputs cast back
    (the rollouts translated back) and pi(x_0) recomputed in x0's dtype (the QP and the secant check then
    run in float64). Roughly half the float64 time of the scan; H, H_next and the rollouts to float32
    accuracy (~1e-5 m over the quadrotor's 4 s horizon, test/core/test_speed_paths.py)."""
    dtype = x0.dtype
    xr, snap_r, cp_r, ctx_r, s = recentre(model, x0, snapshot, cp, ctx)
    f32 = _as_dtype((xr, snap_r, cp_r, ctx_r, env, group_params, u_check), jnp.float32)
    out = by_chunks(lambda gs, ps: _step_derivatives_forward(model, gs, ps, f32[0], f32[4], f32[3], f32[1], f32[2], dt,
                                                             steps, integrator, unroll, zoh, f32[6], positions_only),
                    groups, f32[5], chunk)
    out = _as_dtype(out, dtype)
    xs = out[3] + (s if out[3].shape[-1] == x0.shape[0] else s[jnp.asarray(model.position_indices)])
    u_ofs = [clipped_policy(g, ctx) for g in groups]
    u0 = []
    for g, u_of, p in zip(groups, u_ofs, group_params):
        S0 = jax.vmap(lambda pp, g=g: g.init_state(pp, ctx))(p) if g.stateful else None
        u0.append(jax.vmap(lambda pp, sm, u_of=u_of: u_of(x0, 0, pp, sm)[0])(p, S0))
    return out[:3] + (xs, jnp.concatenate(u0)) + out[5:]


def library_values_and_gradients(model, groups, group_params, x0, env, ctx, snapshot, cp, dt, steps, integrator,
                                 unroll=1, gradient: str = "forward", zoh: bool = True):
    """H (P,), the full grad_x H (P, n), dH/dt (P,), rollouts (P, N+1, n), pi(x0) (P, m).

    gradient: 'forward' (n + 1 tangents in one pass) or 'reverse' (value_and_grad per policy).
    The gradient of the hard min is the gradient of h at the active (minimising) sample.
    """
    n = x0.shape[0]
    if gradient == "forward":
        H, dH, xs, u0 = _tangent_pass(model, groups, group_params, x0, jnp.eye(n + 1, dtype=x0.dtype), env, ctx,
                                      snapshot, cp, dt, steps, integrator, unroll, zoh)
        return H, dH[:, :n], dH[:, n], xs, u0
    if gradient != "reverse":
        raise ValueError(f"gradient: unknown '{gradient}' (known: forward, reverse)")
    z0 = jnp.concatenate([x0, jnp.zeros(1, dtype=x0.dtype)])[None]

    def per_policy(Z):
        H, aux = batched_values(model, groups, group_params, Z, env, ctx, snapshot, cp, dt, steps, integrator, unroll,
                                zoh)
        return H[:, 0], aux

    jac, (xs, u0) = jax.jacrev(per_policy, has_aux=True)(z0)          # (P, 1, n + 1): one cotangent per policy
    H, _ = per_policy(z0)
    return H, jac[:, 0, :n], jac[:, 0, n], xs, u0


def value_and_gradient(model, fn, params, x0, env, ctx, snapshot, cp, dt, steps, integrator, unroll=1, zoh=True):
    """Single-policy convenience: H_T^pi(x0), grad_x (n,), rollout (N+1, n), pi(x0) (m,).

    ``params`` is one policy's parameter dict (unstacked).
    """
    from .registry import PolicyGroup

    group = PolicyGroup("single", fn, (0,))
    stacked = {k: jnp.asarray(v)[None] for k, v in params.items()}
    stacked.setdefault("_index", jnp.zeros(1, dtype=jnp.int32))
    H, grad, _, xs, u0 = library_values_and_gradients(model, (group,), (stacked,), x0, env, ctx, snapshot, cp, dt,
                                                      steps, integrator, unroll, zoh=zoh)
    return H[0], grad[0], xs[0], u0[0]
