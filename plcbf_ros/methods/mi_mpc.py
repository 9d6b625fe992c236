"""MI-MPC baseline (paper Table II): a mixed-integer MPC that commits to exactly one maneuver of the
library (binaries, big-M constraints; Borrelli, Bemporad, Morari, "Predictive Control for Linear and
Hybrid Systems", ch. 16-17), as a safety filter with the common step interface (base.py).

Prediction (one jitted call, ``analyze``): for every maneuver i of the library (P policies), the
command u is held over the first control period dt from x, then pi_i is followed for the horizon
(N steps), giving samples x_ik(u), k = 1 .. N + 1. Of these the samples k in K = {1, 1 + s, 1 + 2 s,
...} U {N + 1} (s = ``stride``) are constrained. Their constraint values h_ik(u) = h(x_ik(u), k dt)
(core/constraints.py: the hard min over obstacles, half-planes and state bounds) are linearised at
the policy's own first input pi_i(x) by forward-mode AD over the m input directions (one primal
rollout of all policies, m tangents vmapped over it):

    h_ik(u) ~ h_ik + g_ik . (u - pi_i(x)).

The same rollout gives H_i = min_{k=0..N} h(x_ik(pi_i(x)), k dt), the maneuver's own value.

Mixed-integer program (host, ``build_milp``), variables u in U = [u_min, u_max] (m), t (m), z in
{0, 1}^P:

    minimise   sum_j w_j t_j,     t_j >= |u_j - u_nom,j|,     w_j = 2 / (u_max,j - u_min,j)
    subject to sum_i z_i = 1
               g_ik . u - M_ik z_i >= min_{v in U} g_ik . v             (i, k) with M_ik > 0
    with       c_ik = eps - h_ik + g_ik . pi_i(x)       (z_i = 1:  g_ik . u >= c_ik, i.e. the linearised
                                                         h_ik(u) >= eps, eps = params.barrier_margin)
               M_ik = c_ik - min_{v in U} g_ik . v       the tightest big-M: the largest violation of the
                                                         row over the box (closed form, per row)

  * rows with M_ik <= 0 hold for every u in the box and are dropped;
  * a maneuver with a row that no u in the box satisfies (max_{v in U} g_ik . v < c_ik) has z_i fixed
    to 0 (its rows dropped); with none left the program is infeasible and no solver is called.
  These two reductions leave the feasible set unchanged. The objective is the L1 norm of the
  intervention in box-normalised units (w_j = 1 / half-width of input j): for the double integrator
  and the quadrotor, whose boxes are the same on every input, the same minimiser as ||u - u_nom||_1;
  for the vehicle it keeps the steering rate (rad/s) and the torque rate (N m/s, box 1e4 times wider)
  comparable.

Solver: the MILP above with HiGHS (scipy.optimize.milp's solver; its feasibility-jump heuristic off,
HIGHS_OPTIONS), time limit ``time_limit`` per step. Measured justification (shared 2-core Xeon; the
programs of two 400-step closed-loop warehouse trials, seeds [0, 0] and [1, 0], P = 64 headings +
nominal, stride 4: 65 x 21 = 1365 sampled rows before the reductions, a median of 21-28 active rows and 8-12
candidate maneuvers after them; 204 of the 755 programs change the nominal), replayed with each solver:
                                      all programs: median   programs that change u_nom: median / p90 / max
  HiGHS, L1 MILP (this module)             2.2-2.9 ms          6-11 ms / 23-43 ms / 59-77 ms
  SCIP 10 (pyscipopt 6.3), L1 MILP         0.9-1.0 ms          12-53 ms / 0.35-0.49 s / 1.8-2 s (time-outs)
  SCIP 10, MIQP sum_j w_j^2 (u_j - u_nom,j)^2   7-9 ms         198-233 ms / 0.7-1.1 s / 2 s (time-outs)
The quadratic objective (PL-CBF's) would cost 20-30x more exactly where the filter acts, with time-outs
at 2 s, and a new dependency (pyscipopt); the 1-norm MILP is the formulation of the cited MI-MPC
literature and HiGHS ships with scipy.
Step time on the same machine (closed loop, medians over the warm steps): quadrotor P = 64: JAX 3.7 ms
(rollouts + 4 tangents), MILP build 0.5 ms, HiGHS 1.6 ms (6-9 ms on steps that change u_nom), total
6.0 ms (p90 12-14 ms); highway (P = 4, stride 4): 1.1 + 0.4 + 1.2 = 2.7 ms.

If the solver finds no feasible point, fails, or times out without an incumbent, the maneuver with the
largest H_i is applied through its own input pi_i(x) (status QP_INFEASIBLE when some H_i > 0, else
NO_SAFE_POLICY). A time-out with an incumbent applies the incumbent (``last_solver_status``
'time_limit'). Same fault rules as PL-CBF: a non-finite state or snapshot gives ``fallback_u``
(NONFINITE_STATE / NONFINITE_SNAPSHOT, no solver call); a non-finite nominal (command, plan or
path) is replaced by pi of the maneuver with the largest H_i (NONFINITE_NOMINAL). The command is
always finite and inside the box.

FilterInfo (P maneuvers, library order):
  H: H_i above. grad_H: NaN. safe: H > 0. volume: zeros (the admissible set of a maneuver is a polytope
  of up to |K| rows in R^m; its volume is not computed). selected: the maneuver with z_i = 1 (the
  fallback's maneuver when the program is infeasible). u_policy: pi_i(x). u_nom: the nominal used.
  LgH, LfH: the held-step equivalents of the min at the active kept sample k* = argmin_k h_ik,
      LgH_i = g_ik* / dt,   LfH_i = (h_ik* - H_i - g_ik* . pi_i(x)) / dt,
  so that H_i + dt (LfH_i + LgH_i . u) = h_ik* + g_ik* . (u - pi_i(x)), the linearised value of that
  sample under u (the same reading as PL-CBF's cbf_condition 'sampled').
  intervention: ||u - u_nom||_2 (as PL-CBF; the L1 objective is ``last_objective``).
  qp_feasible: the MIP returned a point. status: core/status.py. rollouts: every maneuver's own rollout
  from x (P, N + 1, n), or its positions (rollout_output 'positions'). verify_scale: 1.

Statistics of the last step (for benchmarks): ``last_jax_time``, ``last_build_time``,
``last_solve_time`` (s), ``last_nodes`` (branch-and-bound nodes), ``last_solver_status``,
``last_objective``, ``last_rows`` (active rows), ``last_candidates`` (maneuvers not fixed to 0);
``stats`` holds them as a dict.
"""
from __future__ import annotations

import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np
import scipy.sparse as sp
from scipy.optimize import Bounds, LinearConstraint, milp

from ..core import constraints
from ..core.rollout import batched_values
from ..core.snapshot import Snapshot
from ..core.status import Status
from .base import FilterInfo, FilterParams, FilterSpec, HostFilter, _all_finite, _context, _first_call, _pack
from .contract import StepInputs


class Analysis(NamedTuple):
    """What the jitted part returns (library order; K kept samples)."""

    H: jnp.ndarray          # (P,) min_{k=0..N} h along maneuver i's own rollout
    u_policy: jnp.ndarray   # (P, m) pi_i(x)
    h_rows: jnp.ndarray     # (P, K) h_ik at u = pi_i(x)
    g_rows: jnp.ndarray     # (P, K, m) d h_ik / d u at u = pi_i(x)
    u_nom: jnp.ndarray      # (m,) nominal used (pi of the best maneuver when the nominal is non-finite)
    best: jnp.ndarray       # () argmax_i H_i
    x_ok: jnp.ndarray       # ()
    snap_ok: jnp.ndarray    # ()
    nom_ok: jnp.ndarray     # ()
    rollouts: jnp.ndarray   # (P, N + 1, n) or (P, N + 1, d)


def sample_indices(horizon_steps: int, stride: int) -> tuple:
    """The constrained samples k of a maneuver's rollout x_0 .. x_{N+1}: 1, 1 + stride, ..., and N + 1."""
    ks = list(range(1, horizon_steps + 2, stride))
    if ks[-1] != horizon_steps + 1:
        ks.append(horizon_steps + 1)
    return tuple(ks)


def analyze(spec: FilterSpec, params: FilterParams, inp: StepInputs, *, ks: tuple) -> Analysis:
    """All maneuvers' rollouts, H_i, pi_i(x) and the linearised kept samples (jit with spec, ks static)."""
    x, snapshot, u_nom, plan, path = inp.x, inp.snapshot, inp.u_nom, inp.plan, inp.path
    model, lib = spec.model, spec.library
    N, m = spec.horizon_steps, model.m
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    nom_ok = jnp.all(jnp.isfinite(u_nom)) & jnp.all(jnp.isfinite(plan))
    if path is not None:
        nom_ok = nom_ok & jnp.all(jnp.isfinite(path))
    x, snapshot, env, ctx = _context(spec, params, *inp)
    z0 = jnp.concatenate([x, jnp.zeros(1, x.dtype)])[None]
    k_arr = jnp.asarray(ks)
    t_k = k_arr * spec.dt
    t_all = jnp.arange(N + 1) * spec.dt
    pos = model.position_indices

    def h_of(xx, t):
        return constraints.h(xx, t, snapshot, params.constraints, pos, x[jnp.asarray(pos)])

    def kept(v):
        # u held over the first period = pi_i(x) + v for every maneuver; N + 1 steps -> samples 0 .. N + 1
        _, (xs, u0) = batched_values(model, lib.groups, params.policy_params, z0, env, ctx, snapshot,
                                     params.constraints, spec.dt, N + 1, spec.integrator, spec.unroll,
                                     spec.policy_hold == "zoh", V=v[None])
        hk = jax.vmap(lambda xr: jax.vmap(h_of)(xr, t_k))(xs[:, k_arr])
        own = jax.lax.stop_gradient(xs[:, :N + 1])
        H = jnp.min(jax.vmap(lambda xr: jax.vmap(h_of)(xr, t_all))(own), axis=1)
        return hk, (own, u0, H)

    v0 = jnp.zeros(m, x.dtype)

    def one(tangent):
        return jax.jvp(kept, (v0,), (tangent,), has_aux=True)

    hk, dhk, (own, u0, H) = jax.vmap(one, out_axes=(None, 0, None))(jnp.eye(m, dtype=x.dtype))
    g = jnp.moveaxis(dhk, 0, -1)                                        # (P, K, m)
    order = jnp.asarray(lib.order)
    H, u0, hk, g, own = H[order], u0[order], hk[order], g[order], own[order]
    if spec.rollout_output == "positions":
        own = own[:, :, jnp.asarray(pos)]
    best = jnp.argmax(H)
    u_nom_eff = jnp.where(nom_ok, ctx.u_nom, u0[best])
    return Analysis(H, u0, hk, g, u_nom_eff, best, x_ok, snap_ok, nom_ok, own)


class MILP(NamedTuple):
    """The program of one step in scipy.optimize.milp form (columns: u (m), t (m), z (P))."""

    c: np.ndarray
    integrality: np.ndarray
    bounds: Bounds
    constraints: LinearConstraint
    rows: int              # active big-M rows
    candidates: np.ndarray  # (P,) bool: z_i not fixed to 0


def build_milp(h_rows, g_rows, u_policy, u_nom, lo, hi, eps) -> MILP | None:
    """The big-M MILP of the module docstring from the linearised rows; None when no maneuver can be
    chosen (some row of every maneuver fails on the whole box)."""
    h_rows, g_rows, u_policy = np.asarray(h_rows, float), np.asarray(g_rows, float), np.asarray(u_policy, float)
    lo, hi, u_nom = np.asarray(lo, float), np.asarray(hi, float), np.asarray(u_nom, float)
    P, K, m = g_rows.shape
    c = eps - h_rows + np.einsum("pkm,pm->pk", g_rows, u_policy)        # z_i = 1:  g . u >= c
    gl, gh = g_rows * lo, g_rows * hi
    gmin = np.minimum(gl, gh).sum(axis=2)                                # min over the box of g . u
    gmax = np.maximum(gl, gh).sum(axis=2)
    finite = np.all(np.isfinite(c), axis=1) & np.all(np.isfinite(g_rows), axis=(1, 2))
    candidates = finite & ~np.any(gmax < c, axis=1)
    if not np.any(candidates):
        return None
    M = c - gmin
    active = (M > 0) & candidates[:, None]
    ii, kk = np.nonzero(active)
    r = ii.size
    n_var = 2 * m + P
    # big-M rows: g . u - M z_i >= gmin
    data_r = np.concatenate([g_rows[ii, kk].reshape(-1), -M[ii, kk]])
    rows_r = np.concatenate([np.repeat(np.arange(r), m), np.arange(r)])
    cols_r = np.concatenate([np.tile(np.arange(m), r), 2 * m + ii])
    # |u - u_nom| <= t:  t - u >= -u_nom,  t + u >= u_nom
    j = np.arange(m)
    rows_a = np.concatenate([r + j, r + j, r + m + j, r + m + j])
    cols_a = np.concatenate([m + j, j, m + j, j])
    data_a = np.concatenate([np.ones(m), -np.ones(m), np.ones(m), np.ones(m)])
    # sum z = 1
    rows_s = np.full(P, r + 2 * m)
    cols_s = 2 * m + np.arange(P)
    A = sp.csr_array((np.concatenate([data_r, data_a, np.ones(P)]),
                      (np.concatenate([rows_r, rows_a, rows_s]), np.concatenate([cols_r, cols_a, cols_s]))),
                     shape=(r + 2 * m + 1, n_var))
    lb = np.concatenate([gmin[ii, kk], -u_nom, u_nom, [1.0]])
    ub = np.concatenate([np.full(r + 2 * m, np.inf), [1.0]])
    w = 2.0 / (hi - lo)
    cost = np.concatenate([np.zeros(m), w, np.zeros(P)])
    integrality = np.concatenate([np.zeros(2 * m), np.ones(P)])
    bounds = Bounds(np.concatenate([lo, np.zeros(m), np.zeros(P)]),
                    np.concatenate([hi, np.full(m, np.inf), candidates.astype(float)]))
    return MILP(cost, integrality, bounds, LinearConstraint(A, lb, ub), r, candidates)


# HiGHS options beyond scipy.optimize.milp's: the feasibility-jump primal heuristic (HiGHS >= 1.9, on by
# default) costs a fixed ~6 ms per call and never helps here (one binary row sum_i z_i = 1 and a few
# dozen big-M rows): measured on the recorded quadrotor instances, the median solve drops from 6.8 to
# 1.4 ms and the worst from 127 to 67 ms, objectives identical.
HIGHS_OPTIONS = {"mip_heuristic_run_feasibility_jump": False}


def _highs(prob: MILP, options: dict):
    """HiGHS through scipy: milp's own steps (input checks, wrapper, status conversion) so that options
    milp does not forward reach HiGHS; any failure of these private names falls back to milp itself.
    Returns (status 0 optimal / 1 limit / 2 infeasible / 3 unbounded / 4 other, x or None, fun, nodes)."""
    base = {k: v for k, v in options.items() if k in ("time_limit", "disp", "presolve", "node_limit", "mip_rel_gap")}
    extra = {k: v for k, v in options.items() if k not in base}
    if extra:
        try:
            from scipy.optimize._highspy._highs_wrapper import _highs_wrapper
            from scipy.optimize._linprog_highs import _highs_to_scipy_status_message
            from scipy.optimize._milp import _milp_iv

            c, integrality, lb, ub, indptr, indices, data, b_l, b_u, opts = _milp_iv(
                prob.c, prob.integrality, prob.bounds, prob.constraints, base)
            res = _highs_wrapper(c, indptr, indices, data, b_l, b_u, lb, ub, integrality, {**opts, **extra})
            status, _ = _highs_to_scipy_status_message(res.get("status", None), res.get("message", None))
            x = res.get("x", None)
            return status, None if x is None else np.asarray(x, float), res.get("fun", None), res.get("mip_node_count")
        except (ImportError, AttributeError, TypeError, ValueError, KeyError):
            pass
    res = milp(prob.c, integrality=prob.integrality, bounds=prob.bounds, constraints=prob.constraints, options=base)
    return res.status, res.x, res.fun, getattr(res, "mip_node_count", None)


def solve_milp(prob: MILP, m: int, time_limit: float, options: dict | None = None):
    """(u (m,) or None, selected maneuver or None, objective, nodes, status label) from HiGHS."""
    opts = dict(HIGHS_OPTIONS if options is None else options)
    opts.update(time_limit=float(time_limit), disp=False)
    status, x, fun, nodes = _highs(prob, opts)
    label = {0: "optimal", 1: "time_limit", 2: "infeasible", 3: "unbounded"}.get(status, "failed")
    if x is None or status not in (0, 1) or x.shape != prob.c.shape or not np.all(np.isfinite(x)):
        return None, None, np.nan, nodes, label if status != 0 else "failed"
    z = x[2 * m:]
    sel = int(np.argmax(z))
    if not z[sel] > 0.5:
        return None, None, np.nan, nodes, "failed"
    return x[:m], sel, float(fun), nodes, label


class MIMPCFilter(HostFilter):
    """MI-MPC over the library's maneuvers (module docstring): ``step(x, snapshot, u_nom, plan, path)``.

    Args:
      spec, params: as every method (the library is all of spec.library; qp_backend, cbf_condition,
        gradient and verify_step are PL-CBF's and not read here).
      stride: every stride-th sample of each maneuver's rollout (from k = 1, plus k = N + 1) is constrained.
      time_limit: MIP solver time limit per step [s].
      highs_options: HiGHS options (None: HIGHS_OPTIONS; {} for HiGHS's defaults); time_limit is added.
    """

    method = "mi_mpc"

    def __init__(self, spec: FilterSpec, params: FilterParams, stride: int = 4, time_limit: float = 2.0,
                 highs_options: dict | None = None):
        if isinstance(stride, bool) or not isinstance(stride, (int, np.integer)) or stride < 1:
            raise ValueError(f"mi_mpc_stride: must be an integer >= 1, got {stride!r}")
        if not (isinstance(time_limit, (int, float, np.floating)) and np.isfinite(time_limit) and time_limit > 0):
            raise ValueError(f"mi_mpc_time_limit: must be a number > 0 [s], got {time_limit!r}")
        self._init_host(spec, params)
        self.stride = int(stride)
        self.time_limit = float(time_limit)
        self.highs_options = dict(HIGHS_OPTIONS if highs_options is None else highs_options)
        self.sample_indices = sample_indices(spec.horizon_steps, self.stride)
        ks = self.sample_indices
        self._pure = lambda p, *inputs: analyze(spec, p, StepInputs(*inputs), ks=ks)
        self._analyze_packed = jax.jit(lambda *a: _pack(((), self._pure(*a))))
        self._an_layout = None
        self.last_jax_time = self.last_build_time = self.last_solve_time = 0.0
        self.last_nodes = None
        self.last_solver_status = "none"
        self.last_objective = np.nan
        self.last_rows = 0
        self.last_candidates = 0

    @property
    def stats(self) -> dict:
        return {"jax_time": self.last_jax_time, "build_time": self.last_build_time,
                "solve_time": self.last_solve_time, "nodes": self.last_nodes,
                "solver_status": self.last_solver_status, "objective": self.last_objective,
                "rows": self.last_rows, "candidates": self.last_candidates}

    def reset(self) -> None:
        """MI-MPC keeps no state between steps."""

    def analyze(self, x, snapshot: Snapshot, u_nom, plan=None, path=None) -> Analysis:
        """The jitted part of a step (NumPy leaves): rollouts, H_i, pi_i(x) and the linearised rows."""
        args = self._inputs(x, snapshot, u_nom, plan, path)
        if self._an_layout is None:
            flat, self._an_layout = _first_call(self._analyze_packed, lambda *a: ((), self._pure(*a)), args)
        else:
            flat = np.asarray(self._analyze_packed(*args))
        leaves = [flat[a:b].reshape(shape) if dt is None else flat[a:b].reshape(shape).astype(dt)
                  for a, b, shape, dt in self._an_layout]
        return Analysis(*leaves)

    def step(self, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        """Filter one nominal command. Returns (u (m,) np.ndarray, FilterInfo of np arrays)."""
        t0 = time.perf_counter()
        an = self.analyze(x, snapshot, u_nom, plan, path)
        t1 = time.perf_counter()
        self.last_jax_time = t1 - t0
        self.last_build_time = self.last_solve_time = 0.0
        self.last_nodes, self.last_objective, self.last_rows, self.last_candidates = None, np.nan, 0, 0
        lo, hi = np.asarray(self.params.u_min, float), np.asarray(self.params.u_max, float)
        m = self.m
        u_mip, sel = None, None
        if not (an.x_ok and an.snap_ok):
            self.last_solver_status = "skipped"
        else:
            try:
                prob = build_milp(an.h_rows, an.g_rows, an.u_policy, an.u_nom, lo, hi,
                                  float(self.params.barrier_margin))
                t2 = time.perf_counter()
                self.last_build_time = t2 - t1
                if prob is None:
                    self.last_solver_status = "no_candidate"
                else:
                    self.last_rows, self.last_candidates = prob.rows, int(np.sum(prob.candidates))
                    u_mip, sel, self.last_objective, self.last_nodes, self.last_solver_status = solve_milp(
                        prob, m, self.time_limit, self.highs_options)
                    self.last_solve_time = time.perf_counter() - t2
            except Exception:    # a solver failure is a fallback, never raised
                u_mip, sel, self.last_solver_status = None, None, "failed"
        return self._finalize(an, u_mip, sel, lo, hi)

    def _finalize(self, an: Analysis, u_mip, sel, lo, hi):
        feasible = u_mip is not None and bool(np.all(np.isfinite(u_mip)))
        any_safe = bool(np.any(an.H > 0))
        best = int(an.best)
        if not (an.x_ok and an.snap_ok):
            u = np.clip(np.asarray(self.params.fallback_u, float), lo, hi)
            status = Status.NONFINITE_SNAPSHOT if an.x_ok else Status.NONFINITE_STATE
            feasible, sel = False, best
        elif feasible:
            u = np.clip(np.asarray(u_mip, float), lo, hi)
            status = Status.NONFINITE_NOMINAL if not an.nom_ok else (Status.OK if any_safe else Status.NO_SAFE_POLICY)
        else:
            u, sel = np.clip(an.u_policy[best], lo, hi), best
            status = (Status.NONFINITE_NOMINAL if not an.nom_ok else
                      (Status.QP_INFEASIBLE if any_safe else Status.NO_SAFE_POLICY))
        u = np.where(np.isfinite(u), u, np.clip(0.0, lo, hi))
        # held-step equivalents of the min at the active kept sample
        P = an.H.shape[0]
        kstar = np.argmin(an.h_rows, axis=1)
        g_star = an.g_rows[np.arange(P), kstar]
        h_star = an.h_rows[np.arange(P), kstar]
        dt = self.spec.dt
        lgh = g_star / dt
        lfh = (h_star - an.H - np.sum(g_star * an.u_policy, axis=1)) / dt
        n = self.n
        info = FilterInfo(an.H, np.full((P, n), np.nan), lgh, lfh, an.H > 0, np.zeros(P), np.int64(sel),
                          an.u_policy, an.u_nom, np.float64(np.linalg.norm(u - an.u_nom)), np.bool_(feasible),
                          np.int64(int(status)), an.rollouts, np.float64(1.0))
        return u, info
