"""The PL-CBF safety filter (paper Alg. 1) as one jitted step, plus the same-interface baselines.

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
  * no policy with H_i > 0: the policy with the largest H_i is used for the QP (NO_SAFE_POLICY);
  * QP infeasible: the selected policy's own control pi_i*(x) is applied (QP_INFEASIBLE);
  * non-finite nominal: the selected policy's control replaces u_nom (NONFINITE_NOMINAL);
  * non-finite state or snapshot: the configured ``fallback_u`` is applied (NONFINITE_*).
The command returned is always finite and inside the input box.
"""
from __future__ import annotations

import dataclasses
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from . import qp as qp_mod
from .constraints import ConstraintParams, make_constraint_params
from .models import ControlAffineModel, Env
from .policies import Library, PolicyContext
from .rollout import (INTEGRATORS, batched_values, library_values_and_gradients, library_values_and_lie_derivatives,
                      library_values_and_step_derivatives)
from .snapshot import Snapshot, make_snapshot
from .status import Status
from .volume import admissible_fraction

QP_BACKENDS = ("closed_form", "osqp", "qpsolvers")
# 'lie': only L_g H and L_f H + dH/dt (m + 1 forward tangents; the default, grad_H is NaN in FilterInfo);
# 'forward' / 'reverse': the full gradient (n + 1 tangents, or a backward pass), reported in FilterInfo.grad_H.
GRADIENT_MODES = ("lie", "forward", "reverse")
# 'zoh': policies sampled once per rollout step and held over dt (the sampled closed loop, default);
# 'continuous': evaluated at every integrator stage.
POLICY_HOLDS = ("zoh", "continuous")
# 'continuous': eq. 11 with the Lie derivatives at x (first order in the control period dt);
# 'sampled': eq. 11 over one held control period, L_f H ~ (H_next(pi(x)) - H - dH_next pi(x)) / dt and
# L_g H ~ dH_next / dt from a rollout whose first input is held over dt (rollout.py,
# library_values_and_step_derivatives): a . u >= b then reads H_next(u) - eps >= (1 - alpha dt)(H - eps),
# the discrete-time CBF condition, exact up to the linearisation in the held input. Needs alpha dt <= 1.
CBF_CONDITIONS = ("continuous", "sampled")
# How the sampled condition's m input tangents are carried: 'rows' (m copies of the start point),
# 'vmap' (one primal rollout, tangents vmapped), 'reverse' (one primal rollout, one backward pass with an
# offset per policy), 'auto' (reverse for libraries of more than 16 policies, else rows).
TANGENT_LAYOUTS = ("auto", "rows", "vmap", "reverse")
# FilterInfo.rollouts: the predicted 'states' (P, N + 1, n) or only their 'positions' (P, N + 1, d), which
# is what markers and plots use (65 quadrotor rollouts: 6x less to copy out of the step every time).
ROLLOUT_OUTPUTS = ("states", "positions")


class FilterParams(NamedTuple):
    """Traced parameters: changing their values never recompiles (a change of structure does: e.g. state
    bounds or an obstacle_box appearing where there were none, since absent ones are None)."""

    alphas: jnp.ndarray            # (P,)
    policy_params: tuple           # per policy group, dict of stacked arrays
    constraints: ConstraintParams
    u_min: jnp.ndarray             # (m,)
    u_max: jnp.ndarray             # (m,)
    fallback_u: jnp.ndarray        # (m,) command for non-finite state/snapshot
    barrier_margin: jnp.ndarray = 0.0   # () QP tightening eps: alpha (H - eps) (sampled-data robustness)


class FilterInfo(NamedTuple):
    """Diagnostics of one step (arrays; P policies, N horizon steps).

    Attributes:
      H: (P,) H_T per policy. grad_H: (P, n) (NaN with gradient='lie'). LgH: (P, m) g^T grad H.
      LfH: (P,) grad H . f + dH/dt (cbf_condition 'sampled': their held-step equivalents, so that
      H + dt (LfH + LgH . u) is the linearised H_T one period later). safe: (P,) H > 0. volume: (P,) admissible fraction
      of the input box (0 for policies outside the safe set). selected: () index i*.
      u_policy: (P, m) pi_i(x). u_nom: (m,) nominal used. intervention: () ||u - u_nom||.
      qp_feasible: (). status: () Status code. rollouts: (P, N + 1, n) predicted states, or (P, N + 1, d)
      predicted positions with rollout_output 'positions' (SafetyFilter.rollout_positions reads either).
      verify_scale: () verify_step's l: 1 = the QP's input applied, 0 <= l < 1 = backtracked toward the
      policy's input (0: the policy's own input), -1 = no candidate met the exact condition (the one with
      the largest H_next was applied); 1 without verify_step.
    """

    H: jnp.ndarray
    grad_H: jnp.ndarray
    LgH: jnp.ndarray
    LfH: jnp.ndarray
    safe: jnp.ndarray
    volume: jnp.ndarray
    selected: jnp.ndarray
    u_policy: jnp.ndarray
    u_nom: jnp.ndarray
    intervention: jnp.ndarray
    qp_feasible: jnp.ndarray
    status: jnp.ndarray
    rollouts: jnp.ndarray
    verify_scale: jnp.ndarray = 1.0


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


@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """Static structure of a filter (shapes, policy functions): changing it recompiles."""

    model: ControlAffineModel
    library: Library
    horizon_steps: int
    dt: float
    integrator: str = "rk4"
    max_obstacles: int = 8
    max_plan: int = 1
    max_path: int = 1
    unroll: int = 1
    qp_backend: str = "closed_form"
    qp_solver: str = "osqp"
    gradient: str = "lie"
    policy_hold: str = "zoh"
    cbf_condition: str = "continuous"
    tangent_layout: str = "auto"
    verify_step: bool = False
    rollout_output: str = "states"

    def resolved_tangent_layout(self) -> str:
        """'rows', 'vmap' or 'reverse' (rollout.library_values_and_step_derivatives); 'auto': reverse above
        16 policies."""
        if self.tangent_layout != "auto":
            return self.tangent_layout
        return "reverse" if len(self.library) > 16 else "rows"

    def check(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator: unknown '{self.integrator}' (known: {list(INTEGRATORS)})")
        if self.integrator == "exact" and (self.model.linear is None or self.policy_hold != "zoh"):
            raise ValueError(f"integrator: 'exact' needs a linear model (model '{self.model.name}' is "
                             f"{'linear' if self.model.linear is not None else 'not linear'}) and policy_hold 'zoh'")
        if self.horizon_steps < 1:
            raise ValueError("horizon: must be at least one step (horizon >= dt)")
        if not self.dt > 0:
            raise ValueError("dt: must be > 0")
        if self.max_obstacles < 1:
            raise ValueError("max_obstacles: must be >= 1")
        if self.max_plan < 1:
            raise ValueError("max_plan: must be >= 1")
        if self.max_path < 1:
            raise ValueError("max_path: must be >= 1")
        if self.policy_hold not in POLICY_HOLDS:
            raise ValueError(f"policy_hold: unknown '{self.policy_hold}' (known: {list(POLICY_HOLDS)})")
        if self.gradient not in GRADIENT_MODES:
            raise ValueError(f"gradient: unknown '{self.gradient}' (known: {list(GRADIENT_MODES)})")
        if self.cbf_condition not in CBF_CONDITIONS:
            raise ValueError(f"cbf_condition: unknown '{self.cbf_condition}' (known: {list(CBF_CONDITIONS)})")
        if self.cbf_condition == "sampled" and self.gradient != "lie":
            raise ValueError("gradient: cbf_condition 'sampled' differentiates with respect to the held input only; "
                             "use gradient 'lie'")
        if self.rollout_output not in ROLLOUT_OUTPUTS:
            raise ValueError(f"rollout_output: unknown '{self.rollout_output}' (known: {list(ROLLOUT_OUTPUTS)})")
        if self.verify_step and (self.cbf_condition != "sampled" or self.qp_backend != "closed_form"):
            raise ValueError("verify_step: needs cbf_condition 'sampled' and qp_backend 'closed_form'")
        if self.tangent_layout not in TANGENT_LAYOUTS:
            raise ValueError(f"tangent_layout: unknown '{self.tangent_layout}' (known: {list(TANGENT_LAYOUTS)})")
        if self.qp_backend not in QP_BACKENDS:
            raise ValueError(f"qp_backend: unknown '{self.qp_backend}' (known: {list(QP_BACKENDS)})")


def _all_finite(*trees):
    leaves = [jnp.all(jnp.isfinite(leaf)) for t in trees for leaf in jax.tree_util.tree_leaves(t)
              if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves))


def _context(spec: FilterSpec, params: FilterParams, x, snapshot: Snapshot, u_nom, plan, plan_len, path, path_len):
    """Sanitised inputs (non-finite values zeroed so every intermediate stays finite; the output is
    overridden by the fault rules anyway), the Env and the PolicyContext of one step."""
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    x = jnp.where(x_ok, x, 0.0)
    snapshot = Snapshot(jnp.where(snap_ok, snapshot.obstacles, 0.0), snapshot.obstacle_mask,
                        jnp.where(snap_ok, snapshot.friction, 1.0))
    u_nom_clean = jnp.where(jnp.isfinite(u_nom), u_nom, 0.0)
    plan = jnp.where(jnp.isfinite(plan), plan, 0.0)
    d = len(spec.model.position_indices)
    path = jnp.zeros((1, d), x.dtype) if path is None else jnp.where(jnp.isfinite(path), path, 0.0)
    path_len = jnp.asarray(0 if path_len is None else path_len)
    ctx = PolicyContext(params.u_min, params.u_max, u_nom_clean, plan, jnp.abs(plan_len), plan_len > 0,
                        snapshot.friction, path, path_len)
    return x, snapshot, Env(mu=snapshot.friction), ctx


def analyze(spec: FilterSpec, params: FilterParams, x, snapshot: Snapshot, u_nom, plan, plan_len, path=None,
            path_len=None) -> Analysis:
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
    u_nom_clean = ctx.u_nom
    args = (model, lib.groups, params.policy_params, x, env, ctx, snapshot, params.constraints, spec.dt,
            spec.horizon_steps, spec.integrator, spec.unroll)
    zoh = spec.policy_hold == "zoh"
    if spec.cbf_condition == "sampled":
        u_chk = jnp.clip(u_nom_clean, params.u_min, params.u_max)
        H, H_next, dH_next, xs, u_pol, H_chk = library_values_and_step_derivatives(
            *args, zoh=zoh, u_check=u_chk, tangent_layout=spec.resolved_tangent_layout())
        # Secant check at the nominal: where the linear model over-predicts H_next(u_nom), tilt it
        # along d = u_nom - pi(x) so it is exact at both ends (never made more optimistic).
        d = u_chk[None, :] - u_pol                                         # (P, m)
        lin = H_next + jnp.sum(dH_next * d, axis=1)
        gap = jnp.minimum(H_chk - lin, 0.0)
        dd = jnp.sum(d * d, axis=1)
        dH_next = dH_next + jnp.where(dd > 1e-12, gap / jnp.where(dd > 1e-12, dd, 1.0), 0.0)[:, None] * d
        a = dH_next / spec.dt                                              # (P, m)
        lfh = (H_next - H - jnp.sum(dH_next * u_pol, axis=1)) / spec.dt    # (P,)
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
    if spec.rollout_output == "positions":
        xs = xs[:, :, jnp.asarray(model.position_indices)]
    # (P,): K_cbf = {u : a . u >= b} (eq. 11), tightened by barrier_margin: the sampled closed loop
    # then settles at H ~ eps instead of creeping a few O(dt^2) below 0 and losing certification.
    b = -params.alphas * (H - params.barrier_margin) - lfh
    safe = H > 0
    vol = jnp.where(safe, admissible_fraction(a, b, params.u_min, params.u_max), 0.0)
    any_safe = jnp.any(safe)
    best_vol = jnp.max(jnp.where(safe, vol, -1.0))
    candidates = safe & (vol >= best_vol - 1e-9)
    sel = jnp.where(any_safe, jnp.argmax(jnp.where(candidates, H, -jnp.inf)), jnp.argmax(H))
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
    """One complete PL-CBF step with the closed-form QP (jit this with ``spec`` closed over)."""
    an = analyze(spec, params, x, snapshot, u_nom, plan, plan_len, path, path_len)
    u_qp, feasible = qp_mod.solve_box_halfspace(an.u_nom, an.a[an.selected], an.b[an.selected],
                                                params.u_min, params.u_max)
    scale = jnp.ones((), u_qp.dtype)
    if spec.verify_step:
        u_qp, scale = verify_step(spec, params, an, x, snapshot, u_nom, plan, plan_len, path, path_len, u_qp)
    return finalize(params, an, u_qp, feasible, scale)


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
    Cost: one scan of len(BACKTRACK) start points with one policy per group.
    """
    model, lib = spec.model, spec.library
    sel = an.selected
    pi = an.u_policy[sel]
    lam = jnp.asarray(BACKTRACK, x.dtype)
    cands = jnp.clip(pi[None, :] + lam[:, None] * (u_qp - pi)[None, :], params.u_min, params.u_max)   # (C, m)
    xc, snap, env, ctx = _context(spec, params, x, snapshot, u_nom, plan, plan_len, path, path_len)
    z0 = jnp.concatenate([xc, jnp.zeros(1, xc.dtype)])
    Z = jnp.broadcast_to(z0, (len(BACKTRACK), z0.shape[0]))
    fixed = jnp.ones(len(BACKTRACK), bool)
    # the selected policy's row of every group (one scan for all groups; only the group holding it counts)
    ones, holds = [], []
    for g, gp in zip(lib.groups, params.policy_params):
        here = jnp.asarray(g.indices) == sel
        j = jnp.argmax(here)
        ones.append(jax.tree_util.tree_map(lambda a, j=j: jax.lax.dynamic_slice_in_dim(a, j, 1), gp))
        holds.append(jnp.any(here))
    (_, hn), _ = batched_values(model, lib.groups, tuple(ones), Z, env, ctx, snap, params.constraints, spec.dt,
                                spec.horizon_steps, spec.integrator, VERIFY_UNROLL, spec.policy_hold == "zoh",
                                V=cands, fixed_rows=fixed)                       # hn: (groups, C)
    h_next = jnp.sum(jnp.where(jnp.asarray(holds)[:, None], hn, 0.0), axis=0)
    eps = params.barrier_margin
    need = (1.0 - params.alphas[sel] * spec.dt) * (an.H[sel] - eps) + eps
    ok = h_next >= need
    pick = jnp.where(jnp.any(ok), jnp.argmax(ok), jnp.argmax(h_next))     # BACKTRACK is in decreasing l
    return cands[pick], jnp.where(jnp.any(ok), lam[pick], -1.0)


def as_path(path, d: int) -> np.ndarray:
    """(W, d) waypoints from (W, d) or (W, 3) positions (z dropped for planar models); raises ValueError."""
    arr = np.asarray(path, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (d, 3):
        raise ValueError(f"path: must be (W, {d}) or (W, 3) waypoint positions, got shape {arr.shape}")
    return arr[:, :d]


def check_sampled_alphas(names, alphas, dt: float) -> None:
    """The sampled condition H_next >= (1 - alpha dt) H only keeps H > 0 for alpha dt <= 1."""
    for name, a in zip(names, alphas):
        if not a * dt <= 1.0:
            raise ValueError(f"alpha: policy '{name}' has alpha {a:g} > 1/dt = {1.0 / dt:g}, which cbf_condition "
                             "'sampled' cannot use (H_next >= (1 - alpha dt) H would allow H < 0)")


class SafetyFilter:
    """A PL-CBF (or single-policy PCBF) filter with the ``step(x, snapshot, u_nom)`` interface.

    The jitted function is built once; ``params`` may be replaced (same shapes) without
    recompiling. NumPy arrays in, NumPy command and FilterInfo (NumPy leaves) out.
    """

    def __init__(self, spec: FilterSpec, params: FilterParams):
        spec.check()
        if spec.cbf_condition == "sampled":
            check_sampled_alphas(spec.library.names, np.asarray(params.alphas), spec.dt)
        from ..precision import warn_if_float32

        warn_if_float32()
        self.spec = spec
        self.params = params   # normalised by the setter below
        self.policy_names = spec.library.names
        self._pure = jax.jit(lambda p, x, s, u, pl, n, w, nw: _pack(pure_step(spec, p, x, s, u, pl, n, w, nw)))
        self._layout = None      # (shape, dtype) of each output leaf, from the first call
        self._analyze = jax.jit(lambda p, x, s, u, pl, n, w, nw: analyze(spec, p, x, s, u, pl, n, w, nw))
        self._finalize = jax.jit(finalize)
        self._osqp = None
        if spec.qp_backend == "osqp":
            self._osqp = qp_mod.PersistentOSQP(spec.model.m)

    @property
    def params(self) -> FilterParams:
        return self._params

    @params.setter
    def params(self, value: FilterParams):
        """Replace the traced parameters (same shapes): leaves become strongly typed arrays, so a
        Python float, np.float64 or array all hit the same compiled step."""
        self._params = jax.tree_util.tree_map(lambda v: jnp.asarray(np.asarray(v)), value)

    @staticmethod
    def _normalise_snapshot(s: Snapshot) -> Snapshot:
        return Snapshot(np.asarray(s.obstacles, dtype=np.float64), np.asarray(s.obstacle_mask, dtype=bool),
                        np.asarray(s.friction, dtype=np.float64))

    @property
    def n(self):
        return self.spec.model.n

    @property
    def m(self):
        return self.spec.model.m

    def rollout_positions(self, info) -> np.ndarray:
        """(P, N + 1, d) predicted positions of every policy from a FilterInfo of this filter."""
        ro = np.asarray(info.rollouts)
        if self.spec.rollout_output == "positions":
            return ro
        return ro[:, :, list(self.spec.model.position_indices)]

    def empty_snapshot(self, friction: float = 1.0) -> Snapshot:
        return make_snapshot(None, friction, self.spec.max_obstacles)

    def _plan_arrays(self, u_nom, plan):
        """Padded plan and its length; a negative length flags 'no plan' (row 0 = u_nom)."""
        padded = np.zeros((self.spec.max_plan, self.m))
        if plan is None or len(plan) == 0:
            padded[0] = u_nom
            return padded, np.int32(-1)
        plan = np.asarray(plan, float).reshape(-1, self.m)[: self.spec.max_plan]
        padded[: len(plan)] = plan
        return padded, np.int32(len(plan))

    def _path_arrays(self, path):
        """Padded nominal path (max_path, d) and its length. A longer path keeps its newest rows
        (the current target last)."""
        d = len(self.spec.model.position_indices)
        padded = np.zeros((self.spec.max_path, d))
        if path is None or len(path) == 0:
            return padded, np.int32(0)
        path = as_path(path, d)[-self.spec.max_path:]
        padded[: len(path)] = path
        return padded, np.int32(len(path))

    def step(self, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        """Filter one nominal command. Returns (u (m,) np.ndarray, FilterInfo of np arrays).

        plan: optional (K, m) planned inputs (row 0 = now); path: optional (W, d) waypoints of the
        nominal planner, oldest first, its current target last (waypoint-following policies).
        """
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        u_nom = np.asarray(u_nom, dtype=np.float64).reshape(self.m)
        plan_arr, plan_len = self._plan_arrays(u_nom, plan)
        path_arr, path_len = self._path_arrays(path)
        snapshot = self._normalise_snapshot(snapshot)
        if self.spec.qp_backend == "closed_form":
            args = (self.params, x, snapshot, u_nom, plan_arr, plan_len, path_arr, path_len)
            if self._layout is None:
                shapes = jax.eval_shape(lambda *a: pure_step(self.spec, *a), *args)
                self._layout = _layout_of(jax.tree_util.tree_leaves(shapes))
            # One device-to-host copy of one flat buffer (13 separate leaves cost ~0.2 ms here).
            u, info = _unpack(np.asarray(self._pure(*args)), self._layout)
            return u, info
        else:
            an = self._analyze(self.params, x, snapshot, u_nom, plan_arr, plan_len, path_arr, path_len)
            an_np = jax.device_get(an)
            sel = int(an_np.selected)
            lo, hi = np.asarray(self.params.u_min), np.asarray(self.params.u_max)
            args = (an_np.u_nom, an_np.a[sel], float(an_np.b[sel]), lo, hi)
            try:
                if self._osqp is not None:
                    sol = self._osqp.solve(*args)
                else:
                    sol = qp_mod.solve_qpsolvers(*args, solver=self.spec.qp_solver)
            except Exception:  # solver failure is reported as infeasible, never raised
                sol = None
            feasible = sol is not None and bool(np.all(np.isfinite(sol)))
            u_qp = sol if feasible else np.zeros(self.m)
            u, info = self._finalize(self.params, an, u_qp, np.bool_(feasible))
        return np.asarray(u), jax.device_get(info)

    def timed_step(self, x, snapshot, u_nom, plan=None, path=None):
        """step() plus its wall time in ms (blocking until the result is ready)."""
        t0 = time.perf_counter()
        u, info = self.step(x, snapshot, u_nom, plan, path)
        return u, info, (time.perf_counter() - t0) * 1e3


def _pack(out):
    """(u, FilterInfo) -> one flat float buffer (bools and small ints are exact in it)."""
    leaves = jax.tree_util.tree_leaves(out)
    dtype = jnp.result_type(float)
    return jnp.concatenate([jnp.ravel(leaf).astype(dtype) for leaf in leaves])


def _layout_of(leaves):
    """Per output leaf of _pack: (start, stop, shape, dtype or None when no cast is needed)."""
    layout, o = [], 0
    flat_dtype = np.dtype(jnp.result_type(float))
    for leaf in leaves:
        shape, dtype = tuple(leaf.shape), np.dtype(leaf.dtype)
        size = int(np.prod(shape, dtype=int))
        layout.append((o, o + size, shape, None if dtype == flat_dtype else dtype))
        o += size
    return layout


def _unpack(flat: np.ndarray, layout):
    """Inverse of _pack on the host: (u, FilterInfo) of NumPy arrays with their original dtypes.

    The slices are precomputed (_layout_of): this runs on every step, and per-leaf shape
    arithmetic cost ~0.15 ms of Python here.
    """
    leaves = [flat[a:b].reshape(shape) if dtype is None else flat[a:b].reshape(shape).astype(dtype)
              for a, b, shape, dtype in layout]
    return leaves[0], FilterInfo(*leaves[1:])


def make_params(model: ControlAffineModel, library: Library, robot_radius: float = 0.0, halfplanes=None,
                state_lower=None, state_upper=None, fallback_u=None, barrier_margin: float = 0.0,
                obstacle_box=None) -> FilterParams:
    """Assemble FilterParams from a model, a validated library and constraint settings."""
    fb = np.zeros(model.m) if fallback_u is None else np.asarray(fallback_u, float)
    if fb.shape != (model.m,) or not np.all(np.isfinite(fb)):
        raise ValueError(f"fallback_command: must be {model.m} finite numbers")
    cp = make_constraint_params(model.n, robot_radius, halfplanes, state_lower, state_upper, obstacle_box)
    if not barrier_margin >= 0:
        raise ValueError("barrier_margin: must be >= 0")
    return FilterParams(jnp.asarray(library.alphas), library.params, cp, jnp.asarray(model.u_min, dtype=float),
                        jnp.asarray(model.u_max, dtype=float), jnp.asarray(fb), jnp.asarray(float(barrier_margin)))
