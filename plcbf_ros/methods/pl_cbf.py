"""The PL-CBF safety filter (paper Alg. 1) as one jitted step; PCBF is the same with one policy.

    step(x, snapshot, u_nom[, plan, path]) -> (u, FilterInfo)

For every policy pi_i of the library (vmapped per policy type, lax.scan over the horizon):
  H_i = min_t h(phi_t^{pi_i}(x), t)                    (eq. 4, 9), derivatives by AD (forward, or one reverse pass),
  a_i = g(x)^T grad H_i, b_i = -alpha_i H_i - grad H_i . f(x) - dH_i/dt   (K_cbf = {u in U: a_i . u >= b_i}, eq. 11;
       dH_i/dt is the explicit time derivative from moving obstacles, zero for a static snapshot)
  (cbf_condition 'sampled': a_i, b_i from the rollout one held period dt later instead,
       a_i . u >= b_i  <=>  H_i,next(pi_i) + dH_i,next/du (u - pi_i) >= (1 - alpha_i dt) H_i, the
       discrete-time form of eq. 11 over the held step, with dH_next/du tilted along u_nom - pi_i where
       the linear model over-predicts the exactly rolled-out H_next(u_nom);
       see rollout.library_values_and_step_derivatives)
  V_i = Vol(K_cbf(x; pi_i)) exactly (volume.py)
  i*  = argmax_{i: H_i > 0} V_i (eq. 12; ties broken by the larger H_i)
  u*  = argmin_{u in U, a_i* . u >= b_i*} ||u - u_nom||^2  (eq. 13, closed form in the same jit)

Defined behaviour off the nominal path (``FilterInfo.status``):
  * no policy with H_i > 0 (NO_SAFE_POLICY): the policy with the largest H_i is used for the QP
    (uncertified_selection 'largest_h'), or the one whose rollout violates a constraint latest, ties by
    H_i, the previous step's choice kept unless another violates at least uncertified_hysteresis later
    ('latest_violation', select_uncertified; the previous choice is the step state PLCBFState), or the
    largest H_i with the previous choice held unless another's H_i is larger by uncertified_h_hysteresis
    ('held_largest_h', select_held);
  * QP infeasible: the selected policy's own control pi_i*(x) is applied (QP_INFEASIBLE);
  * non-finite nominal: the selected policy's control replaces u_nom (NONFINITE_NOMINAL);
  * non-finite state or snapshot: the configured ``fallback_u`` is applied (NONFINITE_*).
The command returned is always finite and inside the input box.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core import constraints
from ..core import qp as qp_mod
from ..core.rollout import (held_input_next_values, library_values_and_gradients, library_values_and_lie_derivatives,
                      library_values_and_step_derivatives)
from ..core.snapshot import Snapshot
from ..core.status import Status
from ..core.volume import admissible_fraction
from .base import (STATEFUL_SELECTIONS, FilterInfo, FilterParams, FilterSpec, HostFilter, _all_finite, _context,
                   _pack)
from .contract import BatchedStep

class PLCBFState(NamedTuple):
    """What PL-CBF carries between steps: the policy applied last (-1: none, after reset)."""

    previous: jnp.ndarray


def initial_state() -> PLCBFState:
    return PLCBFState(np.int32(-1))


def first_violation(spec: FilterSpec, params: FilterParams, x, snapshot: Snapshot, xs):
    """(P,) index of the first rollout sample k with h(x_k, k dt) <= 0 (N + 1 where there is none): the
    same samples and constraint terms (sensing frontier included) as H_T; xs (P, N + 1, n) full states."""
    pos = spec.model.position_indices
    origin = x[jnp.asarray(pos)]
    ks = jnp.arange(xs.shape[1])
    hk = jax.vmap(lambda xr: jax.vmap(lambda xk, k: constraints.h(xk, k * spec.dt, snapshot, params.constraints, pos,
                                                                   origin))(xr, ks))(xs)
    bad = hk <= 0
    return jnp.where(jnp.any(bad, axis=1), jnp.argmax(bad, axis=1), xs.shape[1])


def select_uncertified(tv, H, previous, hysteresis_steps):
    """The policy applied when none is certified ('latest_violation').

    best = the policy whose first violation tv_i (rollout sample index) is latest, ties broken by the larger
    H_i; the previous choice p (>= 0) is kept unless tv_best - tv_p >= hysteresis_steps (with 0: always
    best). Keeping p avoids flipping between opposite maneuvers whose values cross from step to step.
    """
    latest = tv == jnp.max(tv)
    best = jnp.argmax(jnp.where(latest, H, -jnp.inf))
    p = jnp.clip(previous, 0, tv.shape[0] - 1)
    keep = (previous >= 0) & ((tv[best] - tv[p]) < hysteresis_steps)
    return jnp.where(keep, p, best)


def select_held(H, previous, hysteresis):
    """The policy applied when none is certified ('held_largest_h'): the largest H_i, but the previous
    choice p (>= 0) is kept while max_j H_j - H_p < hysteresis (metres of H_T). With 0 it is 'largest_h'."""
    best = jnp.argmax(H)
    p = jnp.clip(previous, 0, H.shape[0] - 1)
    keep = (previous >= 0) & ((H[best] - H[p]) < hysteresis)
    return jnp.where(keep, p, best)


class Analysis(NamedTuple):
    """Everything up to the QP (shared by the closed-form and the external-solver paths)."""

    H: jnp.ndarray
    grad_H: jnp.ndarray
    safe: jnp.ndarray
    volume: jnp.ndarray
    selected: jnp.ndarray
    u_policy: jnp.ndarray
    a: jnp.ndarray
    b: jnp.ndarray
    lfh: jnp.ndarray
    u_nom: jnp.ndarray
    status: jnp.ndarray       # status before the QP
    bad_input: jnp.ndarray    # state or snapshot non-finite
    rollouts: jnp.ndarray


def sampled_row(H, H_next, dH_next, u_pol, H_chk, u_chk, dt):
    """(a, LfH) of the sampled condition (eq. 11 over one held step) from the rollout values: dH_next tilted
    along d = u_chk - pi(x) where the linear model over-predicts the exactly rolled-out H_next(u_chk), so
    it is exact at both ends (never made more optimistic). Per policy: (P,) / (P, m) arrays."""
    d = u_chk[None, :] - u_pol                                             # (P, m)
    lin = H_next + jnp.sum(dH_next * d, axis=1)
    gap = jnp.minimum(H_chk - lin, 0.0)
    dd = jnp.sum(d * d, axis=1)
    dH_next = dH_next + jnp.where(dd > 1e-12, gap / jnp.where(dd > 1e-12, dd, 1.0), 0.0)[:, None] * d
    return dH_next / dt, (H_next - H - jnp.sum(dH_next * u_pol, axis=1)) / dt


def selected_rows(lib, params: FilterParams, sel):
    """The parameter row of policy ``sel`` in every group (one row per group, so one small scan serves any
    selection under jit) and (groups,) which group holds it."""
    ones, holds = [], []
    for g, gp in zip(lib.groups, params.policy_params):
        here = jnp.asarray(g.indices) == sel
        j = jnp.argmax(here)
        ones.append(jax.tree_util.tree_map(lambda a, j=j: jax.lax.dynamic_slice_in_dim(a, j, 1), gp))
        holds.append(jnp.any(here))
    return tuple(ones), jnp.asarray(holds)


def moving_margin_snapshot(snapshot: Snapshot, margin: float) -> Snapshot:
    """The snapshot with the radius of every moving obstacle (a row with a non-zero velocity) grown by
    ``margin``; rows at rest (a map's pillars, walls as obstacles) keep theirs."""
    obs = jnp.asarray(snapshot.obstacles)
    moving = jnp.any(obs[:, 3:6] != 0.0, axis=1)
    return snapshot._replace(obstacles=obs.at[:, 6].add(jnp.where(moving, margin, 0.0)))


def rollout_clearance(spec: FilterSpec, params: FilterParams, snapshot: Snapshot, xs):
    """(P,) min over each rollout xs (P, N + 1, n), or its positions (P, N + 1, d) when the forward layout kept
    only those, of h against ``snapshot`` (no sensing frontier): H_T of the same samples for another
    obstacle set (the uncertified rule with moving_obstacle_margin)."""
    X = jnp.swapaxes(xs, 0, 1)                                             # (N + 1, P, n or d)
    ts = jnp.arange(X.shape[0]) * spec.dt
    cp = params.constraints._replace(frontier=None)
    full = X.shape[-1] == spec.model.n
    idx = spec.model.position_indices if full else tuple(range(X.shape[-1]))
    return jnp.min(constraints.h_on_samples(X, ts, snapshot, cp, idx), axis=0)


def analyze(spec: FilterSpec, params: FilterParams, x, snapshot: Snapshot, u_nom, plan, plan_len, path=None,
            path_len=None, previous=None) -> Analysis:
    """Rollouts, H_T and gradients of all policies, volumes and selection (Alg. 1 lines 1-5).

    path (max_path, d) / path_len (): the nominal planner's waypoints (PolicyContext.path).
    """
    model, lib = spec.model, spec.library
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    nom_ok = jnp.all(jnp.isfinite(u_nom)) & jnp.all(jnp.isfinite(plan))
    if path is not None:          # a non-finite nominal path is a fault of the nominal, like the plan
        nom_ok = nom_ok & jnp.all(jnp.isfinite(path))
    bad_input = ~(x_ok & snap_ok)
    x, snapshot, env, ctx = _context(spec, params, x, snapshot, u_nom, plan, plan_len, path, path_len)
    as_given = snapshot
    if spec.moving_obstacle_margin > 0:         # every moving obstacle grown: certification, rows, QP alike
        snapshot = moving_margin_snapshot(snapshot, spec.moving_obstacle_margin)
    u_nom_clean = ctx.u_nom
    args = (model, lib.groups, params.policy_params, x, env, ctx, snapshot, params.constraints, spec.dt,
            spec.horizon_steps, spec.integrator, spec.unroll)
    zoh = spec.policy_hold == "zoh"
    # the forward layout may keep only the rollouts' positions where nothing below reads more (then
    # xs comes back (P, N + 1, d) whenever h reads the positions alone)
    positions_only = (spec.rollout_output == "positions" and spec.uncertified_selection != "latest_violation"
                      and len(model.position_indices) < x.shape[0])
    if spec.cbf_condition == "sampled":
        u_chk = jnp.clip(u_nom_clean, params.u_min, params.u_max)
        H, H_next, dH_next, xs, u_pol, H_chk = library_values_and_step_derivatives(
            *args, zoh=zoh, u_check=u_chk, tangent_layout=spec.resolved_tangent_layout(),
            precision=spec.rollout_precision, chunk=spec.policy_chunk,
            positions_only=positions_only)
        a, lfh = sampled_row(H, H_next, dH_next, u_pol, H_chk, u_chk, spec.dt)     # (P, m), (P,)
        grad_H = jnp.full((H.shape[0], x.shape[0]), jnp.nan, dtype=x.dtype)
    elif spec.gradient == "lie":
        H, a, lfh, xs, u_pol = library_values_and_lie_derivatives(*args, zoh=zoh)
        grad_H = jnp.full((H.shape[0], x.shape[0]), jnp.nan, dtype=x.dtype)
    else:
        H, grad_H, dH_dt, xs, u_pol = library_values_and_gradients(*args, spec.gradient, zoh=zoh)
        f, G = model.f(x, env), model.g(x, env)
        a = grad_H @ G                              # (P, m) = (g^T grad H)^T
        lfh = grad_H @ f + dH_dt                    # dH_dt != 0 only for moving obstacles
    order = jnp.asarray(lib.order)
    H, grad_H, a, lfh, xs, u_pol = H[order], grad_H[order], a[order], lfh[order], xs[order], u_pol[order]
    any_safe = jnp.any(H > 0)
    if spec.uncertified_selection == "latest_violation":
        # only evaluated when nothing is certified (under vmap both branches run)
        tv = jax.lax.cond(any_safe, lambda: jnp.full(H.shape, xs.shape[1]),
                          lambda: first_violation(spec, params, x, snapshot, xs))
        prev = jnp.asarray(-1 if previous is None else previous)
        sel_unc = select_uncertified(tv, H, prev, params.uncertified_hysteresis / spec.dt - 1e-9)
    elif spec.uncertified_selection == "held_largest_h":
        sel_unc = select_held(H, jnp.asarray(-1 if previous is None else previous), params.uncertified_h_hysteresis)
    elif spec.moving_obstacle_margin > 0:
        # nothing certified: compare the rollouts' clearance with one inflation (the obstacles as given), so a
        # policy about to enter a pillar's 0.4 m is not preferred to one inside a moving obstacle's extra margin
        sel_unc = jnp.argmax(jax.lax.cond(any_safe, lambda: H, lambda: rollout_clearance(spec, params, as_given, xs)))
    else:
        sel_unc = jnp.argmax(H)
    if spec.rollout_output == "positions" and xs.shape[-1] == x.shape[0]:
        xs = xs[:, :, jnp.asarray(model.position_indices)]
    # (P,): K_cbf = {u : a . u >= b} (eq. 11), tightened by barrier_margin: the sampled closed loop
    # then settles at H ~ eps instead of creeping a few O(dt^2) below 0 and losing certification.
    b = -params.alphas * (H - params.barrier_margin) - lfh
    safe = H > 0
    vol = jnp.where(safe, admissible_fraction(a, b, params.u_min, params.u_max), 0.0)
    any_safe = jnp.any(safe)
    best_vol = jnp.max(jnp.where(safe, vol, -1.0))
    candidates = safe & (vol >= best_vol - 1e-9)
    sel = jnp.where(any_safe, jnp.argmax(jnp.where(candidates, H, -jnp.inf)), sel_unc)
    u_nom_eff = jnp.where(nom_ok, u_nom_clean, u_pol[sel])
    status = jnp.where(bad_input, jnp.where(x_ok, int(Status.NONFINITE_SNAPSHOT), int(Status.NONFINITE_STATE)),
                       jnp.where(~nom_ok, int(Status.NONFINITE_NOMINAL),
                                 jnp.where(any_safe, int(Status.OK), int(Status.NO_SAFE_POLICY))))
    return Analysis(H, grad_H, safe, vol, sel, u_pol, a, b, lfh, u_nom_eff, status, bad_input, xs)


def finalize(params: FilterParams, an: Analysis, u_qp, feasible, verify_scale=1.0):
    """Apply the fallback rules to a QP solution and assemble the command and FilterInfo."""
    u_pol_sel = an.u_policy[an.selected]
    u = jnp.where(feasible, u_qp, u_pol_sel)
    u = jnp.where(an.bad_input, jnp.clip(params.fallback_u, params.u_min, params.u_max), u)
    u = jnp.clip(u, params.u_min, params.u_max)
    status = jnp.where((an.status == int(Status.OK)) & ~feasible, int(Status.QP_INFEASIBLE), an.status)
    status = jnp.where((an.status == int(Status.NO_SAFE_POLICY)) & ~feasible, int(Status.QP_INFEASIBLE), status)
    info = FilterInfo(an.H, an.grad_H, an.a, an.lfh, an.safe, an.volume, an.selected, an.u_policy, an.u_nom,
                      jnp.linalg.norm(u - an.u_nom), feasible, status, an.rollouts,
                      jnp.asarray(verify_scale, u.dtype))
    return u, info


def pure_step(spec: FilterSpec, params: FilterParams, x, snapshot, u_nom, plan, plan_len, path=None, path_len=None):
    """One complete PL-CBF step with the closed-form QP (jit this with ``spec`` closed over), from the
    initial state (no previous choice): (u, FilterInfo)."""
    u, info, _ = pure_step_with_state(spec, params, initial_state(), x, snapshot, u_nom, plan, plan_len, path,
                                      path_len)
    return u, info


def pure_step_with_state(spec: FilterSpec, params: FilterParams, state: PLCBFState, x, snapshot, u_nom, plan,
                         plan_len, path=None, path_len=None):
    """One PL-CBF step carrying PLCBFState (the previous choice, for 'latest_violation'): (u, FilterInfo, state)."""
    an = analyze(spec, params, x, snapshot, u_nom, plan, plan_len, path, path_len, state.previous)
    u_qp, feasible = qp_mod.solve_box_halfspace(an.u_nom, an.a[an.selected], an.b[an.selected],
                                                params.u_min, params.u_max)
    scale = jnp.ones((), u_qp.dtype)
    if spec.verify_step:
        u_qp, scale = verify_step(spec, params, an, x, snapshot, u_nom, plan, plan_len, path, path_len, u_qp)
    u, info = finalize(params, an, u_qp, feasible, scale)
    ok = ~an.bad_input
    return u, info, PLCBFState(jnp.where(ok, an.selected, -1).astype(jnp.int32))


BACKTRACK = (1.0, 0.5, 0.25, 0.125, 0.0)
VERIFY_UNROLL = 4      # the verification scan is tiny (one policy per group): unrolled, its per-step overhead drops


def verify_step(spec: FilterSpec, params: FilterParams, an: Analysis, x, snapshot, u_nom, plan, plan_len, path,
                path_len, u_qp):
    """Exact check of the QP's input against the discrete CBF condition (cbf_condition 'sampled').

    The QP enforces the condition with H_next linearised in the held input; far from pi_i(x) (motor
    forces can move by 20 N) and where the active constraint switches, the linear model over-predicts.
    Here the selected policy is rolled out from x with each candidate u(l) = pi_i(x) + l (u_qp - pi_i(x)),
    l in BACKTRACK, held over the first step, and the largest l with
        H_next(u(l)) - eps >= (1 - alpha_i dt)(H_i - eps)
    is applied (l = 1: the QP's input unchanged). If no candidate satisfies it, the one with the largest
    H_next is applied and the scale returned is -1 (this happens when 0 < H < eps, where the tightened
    condition asks H to grow, and when the horizon's extra sample lowers H whatever the first input).
    Cost: one scan of len(BACKTRACK) start points with one policy per group, h after it
    (rollout.held_input_next_values).
    """
    model, lib = spec.model, spec.library
    sel = an.selected
    pi = an.u_policy[sel]
    lam = jnp.asarray(BACKTRACK, x.dtype)
    cands = jnp.clip(pi[None, :] + lam[:, None] * (u_qp - pi)[None, :], params.u_min, params.u_max)   # (C, m)
    xc, snap, env, ctx = _context(spec, params, x, snapshot, u_nom, plan, plan_len, path, path_len)
    # the selected policy's row of every group (one scan for all groups; only the group holding it counts)
    ones, holds = selected_rows(lib, params, sel)
    if spec.moving_obstacle_margin > 0:         # as in analyze
        snap = moving_margin_snapshot(snap, spec.moving_obstacle_margin)
    hn = held_input_next_values(model, lib.groups, tuple(ones), xc, cands, env, ctx, snap, params.constraints,
                                spec.dt, spec.horizon_steps, spec.integrator, VERIFY_UNROLL,
                                spec.policy_hold == "zoh")                       # hn: (groups, C)
    h_next = jnp.sum(jnp.where(holds[:, None], hn, 0.0), axis=0)
    eps = params.barrier_margin
    need = (1.0 - params.alphas[sel] * spec.dt) * (an.H[sel] - eps) + eps
    ok = h_next >= need
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(h_next))     # BACKTRACK is in decreasing l
    return cands[pick], jnp.where(jnp.any(ok), lam[pick], -1.0)


def check_sampled_alphas(names, alphas, dt: float) -> None:
    """The sampled condition H_next >= (1 - alpha dt) H only keeps H > 0 for alpha dt <= 1."""
    for name, a in zip(names, alphas):
        if not a * dt <= 1.0:
            raise ValueError(f"alpha: policy '{name}' has alpha {a:g} > 1/dt = {1.0 / dt:g}, which cbf_condition "
                             "'sampled' cannot use (H_next >= (1 - alpha dt) H would allow H < 0)")


class SafetyFilter(HostFilter):
    """A PL-CBF (or single-policy PCBF) filter with the ``step(x, snapshot, u_nom)`` interface.

    The jitted function is built once; ``params`` may be replaced (same shapes) without
    recompiling. NumPy arrays in, NumPy command and FilterInfo (NumPy leaves) out.
    """

    method = "pl_cbf"

    def __init__(self, spec: FilterSpec, params: FilterParams):
        if spec.cbf_condition == "sampled":
            check_sampled_alphas(spec.library.names, np.asarray(params.alphas), spec.dt)
        self._init_host(spec, params)
        self._pure = jax.jit(lambda p, x, s, u, pl, n, w, nw: _pack(pure_step(spec, p, x, s, u, pl, n, w, nw)))
        self._stateful = spec.uncertified_selection in STATEFUL_SELECTIONS
        self._fn_state = lambda st, p, *a: pure_step_with_state(spec, p, st, *a)
        self._pure_state = jax.jit(lambda st, *a: _pack(self._fn_state(st, *a)))
        self.state = initial_state()
        self._analyze = jax.jit(lambda p, x, s, u, pl, n, w, nw: analyze(spec, p, x, s, u, pl, n, w, nw))
        self._finalize = jax.jit(finalize)
        self._osqp = None
        if spec.qp_backend == "osqp":
            self._osqp = qp_mod.PersistentOSQP(spec.model.m)

    def reset(self) -> None:
        """Forget the previous choice (uncertified_selection 'latest_violation' / 'held_largest_h'; the only
        state PL-CBF keeps)."""
        self.state = initial_state()

    def step_with_state(self, state: PLCBFState, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        """The pure step from ``state``: (u, FilterInfo, new state); ``self.state`` is not touched."""
        if not self._stateful:
            u, info = self._step(x, snapshot, u_nom, plan, path)
            return u, info, state
        args = (PLCBFState(np.int32(state.previous)),) + self._inputs(x, snapshot, u_nom, plan, path)
        leaves = self._call_packed(self._pure_state, self._fn_state, args, leaves=True)
        return leaves[0], FilterInfo(*leaves[1:-1]), PLCBFState(np.int32(leaves[-1]))

    def batched_step(self) -> BatchedStep:
        """The pure step of one robot for methods/batch.py (closed-form QP only: the others solve on the host)."""
        if self.spec.qp_backend != "closed_form":
            raise ValueError("qp_backend: the batched step needs 'closed_form'")
        spec, params = self.spec, self.params
        if spec.uncertified_selection not in STATEFUL_SELECTIONS:
            return BatchedStep(lambda state, inp: (pure_step(spec, params, *inp), state))

        def pure(previous, inp):        # the previous uncertified choice carried per robot (-1: none)
            u, info, st = pure_step_with_state(spec, params, PLCBFState(previous), *inp)
            return (u, info), st.previous

        return BatchedStep(pure, init=lambda B: jnp.full(B, -1, jnp.int32))

    def step(self, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        """Filter one nominal command. Returns (u (m,) np.ndarray, FilterInfo of np arrays).

        plan: optional (K, m) planned inputs (row 0 = now); path: optional (W, d) waypoints of the
        nominal planner, oldest first, its current target last (waypoint-following policies).
        """
        if self._stateful:
            u, info, self.state = self.step_with_state(self.state, x, snapshot, u_nom, plan, path)
            return u, info
        return self._step(x, snapshot, u_nom, plan, path)

    def _step(self, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        args = self._inputs(x, snapshot, u_nom, plan, path)
        if self.spec.qp_backend == "closed_form":
            return self._call_packed(self._pure, lambda *a: pure_step(self.spec, *a), args)
        an = self._analyze(*args)
        an_np = jax.device_get(an)
        sel = int(an_np.selected)
        lo, hi = np.asarray(self.params.u_min), np.asarray(self.params.u_max)
        qp_args = (an_np.u_nom, an_np.a[sel], float(an_np.b[sel]), lo, hi)
        try:
            if self._osqp is not None:
                sol = self._osqp.solve(*qp_args)
            else:
                sol = qp_mod.solve_qpsolvers(*qp_args, solver=self.spec.qp_solver)
        except Exception:  # solver failure is reported as infeasible, never raised
            sol = None
        feasible = sol is not None and bool(np.all(np.isfinite(sol)))
        u_qp = sol if feasible else np.zeros(self.m)
        u, info = self._finalize(self.params, an, u_qp, np.bool_(feasible))
        return np.asarray(u), jax.device_get(info)
