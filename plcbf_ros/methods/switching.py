"""Nominal-then-backup candidate rollouts: the shared core of the switching methods (MPS, gatekeeper).

A candidate with switching step s follows the nominal for s control steps and the backup after:
  u_k = u_nom                  for k = 0 (when s >= 1: the command received now, held over dt),
  u_k = pi_nom(x_k)            for 1 <= k < s (the library's nominal policy predicts the planner),
  u_k = pi_b(x_k)              for k >= s,
and its value is H(s) = min_{k = 0 .. s + N} h(x_k, k dt): the nominal phase plus a full backup horizon
of N = spec.horizon_steps steps (s = 0 is the backup from now, H_T^{pi_b}(x) of eq. 9). All candidates
advance in one vmapped lax.scan of max(s) + N steps; samples past a candidate's own s + N are masked.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp

from ..core import constraints
from ..core.registry import PolicyGroup
from ..core.rollout import batched_values
from ..core.status import Status
from .base import FilterInfo, FilterParams, FilterSpec, _all_finite, _context
from .contract import StepInputs


class Candidates(NamedTuple):
    """Values of the candidates (C,), their inputs over the first L steps (C, L, m; [:, 0] is the
    input applied now) and rollouts (C, max_switch + N + 1, n or d)."""

    H: jnp.ndarray
    u0: jnp.ndarray
    rollouts: jnp.ndarray


def _row(tree, i):
    return jax.tree_util.tree_map(lambda a: a[i], tree)


def _tile(tree, c):
    return jax.tree_util.tree_map(lambda a: jnp.broadcast_to(a, (c,) + a.shape), tree)


def switched_group(group: PolicyGroup) -> PolicyGroup:
    """A policy group whose member q runs a nominal phase before step q['s'] and the backup (q['bk'],
    a row of ``group``'s stacked parameters) from it. The nominal phase is either predicted
    (q['replay'] False: ctx.u_nom at step 0, then the nominal policy q['nom']) or replayed
    (q['replay'] True: the stored inputs q['seq'][k], a committed trajectory). A stateful backup
    (retrace) keeps its memory through."""
    fn = group.fn

    def pick(k, q, ctx, u_n, u_b):
        predicted = jnp.where((k == 0) & (q["s"] > 0), ctx.u_nom, u_n)
        stored = q["seq"][jnp.clip(k, 0, q["seq"].shape[0] - 1)]
        return jnp.where(k < q["s"], jnp.where(q["replay"], stored, predicted), u_b)

    if not group.stateful:
        def pi(x, k, q, ctx):
            return pick(k, q, ctx, fn(x, k, q["nom"], ctx), fn(x, k, q["bk"], ctx))

        return PolicyGroup("switched", pi, tuple(range(1)))

    def pi_state(x, k, q, ctx, mem):
        u_n, m_n = fn(x, k, q["nom"], ctx, mem)
        u_b, m_b = fn(x, k, q["bk"], ctx, mem)
        return pick(k, q, ctx, u_n, u_b), jnp.where(k < q["s"], m_n, m_b)

    def init_state(q, ctx):
        return group.init_state(q["bk"], ctx)

    return PolicyGroup("switched", pi_state, tuple(range(1)), init_state)


class Prepared(NamedTuple):
    """One step's sanitised inputs and fault flags (``prepare``): x, snapshot, env, ctx (ctx.u_nom clipped to
    the input box: what a candidate's first step holds), u_clean (the finite nominal, unclipped),
    bad (state or snapshot non-finite), x_ok, nom_ok."""

    x: jnp.ndarray
    snapshot: object
    env: object
    ctx: object
    u_clean: jnp.ndarray
    bad: jnp.ndarray
    x_ok: jnp.ndarray
    nom_ok: jnp.ndarray


def candidate_values(spec: FilterSpec, params: FilterParams, prep: Prepared, switch, max_switch: int, *,
                     nominal_index: int | None = None, replay=None, seq=None) -> Candidates:
    """H(s) for each switching step of ``switch`` (C,) ints in [0, max_switch] (module docstring), from the
    prepared step ``prep``.

    The backup is library policy 0; the nominal phase uses library policy ``nominal_index`` (None:
    only the received command, so every s must be 0 or 1). replay (C,) bools / seq (C, L, m): rows
    whose nominal phase replays stored inputs instead (gatekeeper's committed trajectory).
    Candidates.u0 holds each row's inputs over its first max(max_switch, 1) steps, (C, L, m).
    """
    x, snapshot, env, ctx = prep.x, prep.snapshot, prep.env, prep.ctx
    lib = spec.library
    if len(lib.groups) != 1:
        raise ValueError("switching methods take one or two policies (backup_policy, nominal_policy)")
    group, gp = lib.groups[0], params.policy_params[0]
    C = switch.shape[0]
    L = max(max_switch, 1)
    m = spec.model.m
    p_bk = _row(gp, 0)
    p_nom = _row(gp, 1 if nominal_index is None else nominal_index)
    replay = jnp.zeros(C, bool) if replay is None else replay
    seq = jnp.zeros((C, L, m), x.dtype) if seq is None else seq
    q = {"bk": _tile(p_bk, C), "nom": _tile(p_nom, C), "s": switch, "replay": replay, "seq": seq,
         "_index": jnp.arange(C)}
    steps = max_switch + spec.horizon_steps
    z0 = jnp.concatenate([x, jnp.zeros(1, x.dtype)])[None]
    sgroup = switched_group(group)
    _, (xs, _) = batched_values(spec.model, (sgroup,), (q,), z0, env, ctx, snapshot, params.constraints, spec.dt,
                                steps, spec.integrator, spec.unroll, spec.policy_hold == "zoh")
    ks = jnp.arange(steps + 1)
    o = x[jnp.asarray(spec.model.position_indices)]          # the sensing frontier's origin (if any)
    h = jax.vmap(lambda xc: jax.vmap(lambda xk, k: constraints.h(xk, k * spec.dt, snapshot, params.constraints,
                                                                 spec.model.position_indices, o))(xc, ks))(xs)
    live = ks[None, :] <= (switch[:, None] + spec.horizon_steps)
    H = jnp.min(jnp.where(live, h, jnp.inf), axis=1)
    # the inputs each row applied over its first L steps (its nominal phase, for a commitment)
    if sgroup.stateful:
        mem = jax.vmap(lambda qc: sgroup.init_state(qc, ctx))(q)

        def u_at(qc, xk, k, mc):
            return sgroup.fn(xk, k, qc, ctx, mc)[0]
    else:
        mem = jnp.zeros(C)

        def u_at(qc, xk, k, mc):
            return sgroup.fn(xk, k, qc, ctx)
    U = jax.vmap(lambda qc, xc, mc: jax.vmap(lambda xk, k: u_at(qc, xk, k, mc))(xc[:L], ks[:L]))(q, xs, mem)
    U = jnp.clip(U, ctx.u_min, ctx.u_max)
    if spec.rollout_output == "positions":
        xs = xs[:, :, jnp.asarray(spec.model.position_indices)]
    return Candidates(H, U, xs)


def inputs_ok(x, snapshot, u_nom, plan, path):
    """(bad_input, x finite, nominal finite) of one step (the fault rules of base.py)."""
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    nom_ok = jnp.all(jnp.isfinite(u_nom)) & jnp.all(jnp.isfinite(plan))
    if path is not None:
        nom_ok = nom_ok & jnp.all(jnp.isfinite(path))
    return ~(x_ok & snap_ok), x_ok, nom_ok


def prepare(spec: FilterSpec, params: FilterParams, inp: StepInputs) -> Prepared:
    """Sanitised inputs and the fault flags of one step (Prepared)."""
    bad, x_ok, nom_ok = inputs_ok(inp.x, inp.snapshot, inp.u_nom, inp.plan, inp.path)
    x, snapshot, env, ctx = _context(spec, params, *inp)
    u_clean = ctx.u_nom
    ctx = ctx._replace(u_nom=jnp.clip(u_clean, params.u_min, params.u_max))
    return Prepared(x, snapshot, env, ctx, u_clean, bad, x_ok, nom_ok)


def single_fallback_info(params: FilterParams, prep: Prepared, u, H, u_backup, nominal_applied, rollouts):
    """The command (fault rules applied) and FilterInfo of a switching method (one policy row: the backup).

    H: () value of the trajectory the method commits to; the nominal reported is the finite nominal, or
    the backup's input u_backup when it was not finite; LgH / LfH are not computed by these methods
    (zeros); volume is 1 when the nominal was applied, 0 when the backup was (the admissible share of
    the input box is all or nothing in a switching method).
    """
    bad, x_ok, nom_ok, n = prep.bad, prep.x_ok, prep.nom_ok, prep.x.shape[0]
    u_nom = jnp.where(nom_ok, prep.u_clean, u_backup)
    u = jnp.where(bad, params.fallback_u, u)
    u = jnp.clip(u, params.u_min, params.u_max)
    status = jnp.where(bad, jnp.where(x_ok, int(Status.NONFINITE_SNAPSHOT), int(Status.NONFINITE_STATE)),
                       jnp.where(~nom_ok, int(Status.NONFINITE_NOMINAL),
                                 jnp.where(H > 0, int(Status.OK), int(Status.NO_SAFE_POLICY))))
    m = u.shape[0]
    info = FilterInfo(H[None], jnp.full((1, n), jnp.nan, u.dtype), jnp.zeros((1, m), u.dtype),
                      jnp.zeros(1, u.dtype), (H > 0)[None], jnp.where(nominal_applied, 1.0, 0.0)[None].astype(u.dtype),
                      jnp.zeros((), jnp.int32), u_backup[None], u_nom, jnp.linalg.norm(u - u_nom),
                      jnp.asarray(True), status, rollouts, jnp.ones((), u.dtype))
    return u, info
