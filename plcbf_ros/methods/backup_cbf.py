"""Backup CBF (Chen, Jankovic, Santillo, Ames, "Backup Control Barrier Functions: Formulation and
Comparative Study", CDC 2021) with the common safety-filter interface (base.py).

    step(x, snapshot, u_nom[, plan, path]) -> (u, FilterInfo)

The single library policy is the backup pi_b. From the current state x its closed-loop flow
phi_k(x) (k = 0 .. N, the spec's integrator, dt and horizon, the policy held per step as everywhere
else: rollout.batched_values, so a stateful backup such as the quadrotor's ``retrace`` carries its
memory exactly as in PCBF) is rolled out, and every ``stride``-th sample k (always k = N) gives one
CBF constraint on the input, all of them in ONE QP per step:

    u* = argmin ||u - u_nom||^2  s.t.  a_k . u >= b_k (every sample k, plus the terminal row), u in [u_min, u_max].

Rows (alpha = params.alphas[0], eps = params.barrier_margin, h_k = h(phi_k(x), k dt)):

  * cbf_condition 'continuous' (the paper's form):
        dh_k/dx . (f(x) + g(x) u) + dh_k/dt >= -alpha (h_k - eps),
    i.e. a_k = L_g h_k, b_k = -alpha (h_k - eps) - (L_f h_k + dh_k/dt); the sensitivities
    dh_k/dx = grad h(phi_k) dPhi_k/dx are never formed: forward-mode AD (jax.jacfwd) through the
    rollout along the m + 1 directions (g_j(x), 0) and (f(x), 1) in (x, t) gives them directly.
  * cbf_condition 'sampled' (the discrete-time form for inputs held over one control period, what
    the shipped highway and quadrotor configurations use): with x_1(u) = x advanced over dt with u
    held and the backup from x_1 on (sample k of that shifted rollout = sample k + 1 of an (N + 1)-step
    rollout whose first input is u: batched_values' held first step V),
        h_k^+(pi_b) + dh_k^+/du (u - pi_b(x)) >= (1 - alpha dt)(h_k - eps) + eps,
    h_k^+(u) = h(phi_k(x_1(u)), (k + 1) dt), linearised at u = pi_b(x) by forward-mode AD w.r.t. the held
    input (m tangents). Stored as a_k = dh_k^+/du / dt, LfH_k = (h_k^+ - h_k - dh_k^+/du . pi_b) / dt,
    b_k = -alpha (h_k - eps) - LfH_k (the same a . u >= b convention and units as PL-CBF's rows).
    Needs alpha dt <= 1 (checked).
  * terminal set, when ``terminal_speed`` >= 0: h_S(x) = terminal_speed - ||x[model.velocity_indices]||
    at the last sample (phi_N, or phi_N(x_1(u)) for 'sampled'), one more row of the same form
    (barrier_margin included, in h_S's units). ``terminal_speed`` < 0 leaves the row out: for the
    highway's lane changes and the quadrotor's retrace no invariant terminal set is known (neither
    comes to rest within the horizon), so the configurations leave it off (METHOD_OPTIONS default -1);
    for a braking backup (the double integrator's or the vehicle's ``stop``) {|v| <= small} is the
    natural one (the backup keeps it: it stays at rest).

QP solver: solved on the host with ``qpsolvers.solve_qp`` and the dense active-set solver DAQP by
default. Measured here (qpsolvers 4.13, 200 random feasible problems, unit-normal rows, box [-1, 1]^m):
m = 2 with 62 rows: daqp 25 us, quadprog 40 us, osqp 1.0 ms (median per solve); m = 4 with 82 rows:
daqp 27 us, quadprog 43 us, osqp 1.2 ms. daqp and quadprog agree to 1e-14 and are exact to 1e-15;
OSQP (sparse ADMM, default tolerances) violates rows by up to 1e-3 and is 40x slower on these tiny
dense problems, which are what an active-set method is made for. The constructor keyword ``solver``
picks another qpsolvers solver; the spec's ``qp_solver`` is used instead only when the configuration
says ``qp_backend: qpsolvers`` (the default spec value 'osqp' is otherwise ignored: with the shipped
``qp_backend: closed_form`` there is no closed form for many rows, and daqp is used). Rows are
normalised to unit norm before the solve (the feasible set is unchanged) and the solution is checked
against every row and the box; a solver failure, an infeasible problem, a check that fails or
non-finite rows give the backup's own input pi_b(x) (status QP_INFEASIBLE). Nothing is raised.

Faults (as in base.py / pl_cbf.py): non-finite state or snapshot -> ``fallback_u`` (NONFINITE_STATE /
NONFINITE_SNAPSHOT; no QP is solved); non-finite nominal (command, plan or path) -> u_nom := pi_b(x)
(NONFINITE_NOMINAL); H = min_{k=0..N} h_k <= 0 -> NO_SAFE_POLICY (the QP's input is still applied when
it is feasible). The command is always finite and inside the input box.

FilterInfo (P = 1): H (1,) = min over ALL samples k = 0..N of h_k (hard min; the stride thins the
constraints, not the certificate); grad_H NaN (1, n); LgH (1, m) / LfH (1,) = a_k / LfH_k of the row of
the minimising sample k* = argmin_k h_k among the constrained samples (the row of the hard min's
active term, as PL-CBF's L_g H is the derivative at the active sample); volume (1,) = admissible
fraction of the input box under that row alone (volume.admissible_fraction; 0 when H <= 0), an upper
bound of the fraction admissible under all rows; selected 0; u_policy (1, m) = pi_b(x); rollouts
(1, N + 1, n) or (1, N + 1, d) (spec.rollout_output): the backup rollout from x; verify_scale 1.

Cost: one jitted call (rollout, forward tangents, rows) -> one host QP -> a NumPy finalize. Measured
(timed_step, median of 200 warm steps, float64, a shared 2-core CPU at load ~2, so +-40 % between runs):
highway with the brake backup (61 rows) 0.6-1.05 ms per step (QP ~0.1-0.2 ms of it; PCBF stop 0.42 ms in
the same runs); quadrotor with retrace (81 rows, 28 obstacle slots) 0.78-0.97 ms (PCBF retrace 0.74-0.80 ms).
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core import constraints
from ..core.rollout import batched_values
from ..core.snapshot import Snapshot
from ..core.status import Status
from ..core.volume import admissible_fraction
from .base import FilterInfo, FilterParams, FilterSpec, HostFilter, _all_finite, _context, _first_call, _pack
from .contract import BatchedStep, StepInputs

DEFAULT_SOLVER = "daqp"
# Accept a QP solution that violates a unit-normalised row or the box by at most this (plus a
# relative part of |b|): an exact active-set solution is ~1e-15 off; anything worse is a failure.
FEAS_TOL = 1e-7
# tight tolerances for the iterative solvers a user may pick (their defaults leave rows violated ~1e-3)
_SOLVER_OPTIONS = {"osqp": dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=20000)}


class Analysis(NamedTuple):
    """Everything up to the QP (one jitted call)."""

    H: jnp.ndarray            # (1,) min_k h_k over all samples
    a: jnp.ndarray            # (R, m) rows a_k . u >= b_k
    b: jnp.ndarray            # (R,)
    lfh: jnp.ndarray          # (R,) LfH_k of each row
    active: jnp.ndarray       # () row of the minimising constrained sample
    safe: jnp.ndarray         # (1,) H > 0
    volume: jnp.ndarray       # (1,)
    u_policy: jnp.ndarray     # (1, m) pi_b(x)
    u_nom: jnp.ndarray        # (m,) nominal used (pi_b(x) when the nominal is non-finite)
    status: jnp.ndarray       # () status before the QP
    bad_input: jnp.ndarray    # () state or snapshot non-finite
    rollouts: jnp.ndarray     # (1, N + 1, n or d)


class HostBox(NamedTuple):
    """NumPy copies of the params the host QP and finalize read (u_min, u_max, fallback_u)."""

    u_min: np.ndarray
    u_max: np.ndarray
    fallback_u: np.ndarray


def sample_indices(steps: int, stride: int) -> np.ndarray:
    """Constrained samples: every stride-th of 0..steps, the last (steps) always included."""
    ks = list(range(0, steps + 1, stride))
    if ks[-1] != steps:
        ks.append(steps)
    return np.asarray(ks, dtype=np.int32)


def _speed(v):
    """||v|| with a finite (zero) derivative at v = 0."""
    sq = jnp.sum(v * v)
    pos = sq > 1e-18
    return jnp.where(pos, jnp.sqrt(jnp.where(pos, sq, 1.0)), 0.0)


def analyze(spec: FilterSpec, params: FilterParams, inp: StepInputs, *, terminal_speed: float,
            stride: int) -> Analysis:
    """Backup rollout, per-sample constraint rows (forward-mode sensitivities) and the fault status."""
    x, snapshot, u_nom, plan, path = inp.x, inp.snapshot, inp.u_nom, inp.plan, inp.path
    model, lib = spec.model, spec.library
    n, m, N, dt = model.n, model.m, spec.horizon_steps, spec.dt
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    nom_ok = jnp.all(jnp.isfinite(u_nom)) & jnp.all(jnp.isfinite(plan))
    if path is not None:
        nom_ok = nom_ok & jnp.all(jnp.isfinite(path))
    bad_input = ~(x_ok & snap_ok)
    x, snapshot, env, ctx = _context(spec, params, *inp)
    cp = params.constraints
    zoh = spec.policy_hold == "zoh"
    ks = jnp.asarray(sample_indices(N, stride))
    terminal = terminal_speed >= 0
    vel = jnp.asarray(model.velocity_indices) if terminal else None
    z0 = jnp.concatenate([x, jnp.zeros(1, x.dtype)])

    def states(z, v, steps):
        """Backup rollout from z = (x, t0): (steps + 1, n) states [with v: u_0 = pi_b(x) + v held], pi_b(x)."""
        out = batched_values(model, lib.groups, params.policy_params, z[None], env, ctx, snapshot, cp, dt, steps,
                             spec.integrator, spec.unroll, zoh, V=None if v is None else v[None])
        xs, u0 = out[1]
        return xs[0], u0[0]

    def h_at(xk, t):
        o = x[jnp.asarray(model.position_indices)]       # the sensing frontier's origin (if any): the state now
        return jax.vmap(lambda xx, tt: constraints.h(xx, tt, snapshot, cp, model.position_indices, o))(xk, t)

    def h_term(xN):
        return jnp.asarray(terminal_speed, xN.dtype) - _speed(xN[vel])

    alpha, eps = params.alphas[0], params.barrier_margin
    if spec.cbf_condition == "continuous":
        G, f = model.g(x, env), model.f(x, env)
        dirs = jnp.concatenate([jnp.concatenate([G.T, jnp.zeros((m, 1), x.dtype)], axis=1),
                                jnp.concatenate([f, jnp.ones(1, x.dtype)])[None]])        # (m + 1, n + 1)

        def rows_fn(c):
            z = z0 + c @ dirs
            xs, u0 = states(z, None, N)
            vals = h_at(xs[ks], z[n] + ks * dt)
            if terminal:
                vals = jnp.concatenate([vals, h_term(xs[N])[None]])
            return vals, (vals, xs, u0)

        J, (vals, xs, u0) = jax.jacfwd(rows_fn, has_aux=True)(jnp.zeros(m + 1, x.dtype))
        a, lfh = J[:, :m], J[:, m]
        h_all = h_at(xs, jnp.arange(N + 1) * dt)
        b = -alpha * (vals - eps) - lfh
    else:
        def rows_fn(v):
            xs, u0 = states(z0, v, N + 1)                  # (N + 2, n): sample k + 1 = shifted sample k
            nxt = h_at(xs[ks + 1], (ks + 1) * dt)
            if terminal:
                nxt = jnp.concatenate([nxt, h_term(xs[N + 1])[None]])
            return nxt, (nxt, xs, u0)

        J, (nxt, xs_ext, u0) = jax.jacfwd(rows_fn, has_aux=True)(jnp.zeros(m, x.dtype))
        xs = xs_ext[:N + 1]
        h_all = h_at(xs, jnp.arange(N + 1) * dt)
        now = h_all[ks]
        if terminal:
            now = jnp.concatenate([now, h_term(xs[N])[None]])
        a = J / dt
        lfh = (nxt - now - J @ u0) / dt
        b = -alpha * (now - eps) - lfh
    H = jnp.min(h_all)[None]
    active = jnp.argmin(h_all[ks])
    safe = H > 0
    vol = jnp.where(safe, admissible_fraction(a[active][None], b[active][None], params.u_min, params.u_max), 0.0)
    u_nom_eff = jnp.where(nom_ok, ctx.u_nom, u0)
    status = jnp.where(bad_input, jnp.where(x_ok, int(Status.NONFINITE_SNAPSHOT), int(Status.NONFINITE_STATE)),
                       jnp.where(~nom_ok, int(Status.NONFINITE_NOMINAL),
                                 jnp.where(safe[0], int(Status.OK), int(Status.NO_SAFE_POLICY))))
    ro = xs[None]
    if spec.rollout_output == "positions":
        ro = ro[:, :, jnp.asarray(model.position_indices)]
    return Analysis(H, a, b, lfh, active, safe, vol, u0[None], u_nom_eff, status, bad_input, ro)


def solve_rows(u_nom, a, b, lo, hi, solver: str = DEFAULT_SOLVER):
    """argmin ||u - u_nom||^2 s.t. a u >= b (rows), lo <= u <= hi; None when infeasible or failed.

    Rows are scaled to unit normals first; a row with a ~ 0 reads 0 >= b: dropped when b <= 0, the QP
    is infeasible when b > 0. The returned solution is checked against every row and the box."""
    import qpsolvers

    a, b = np.asarray(a, float), np.asarray(b, float)
    if not (np.isfinite(a).all() and np.isfinite(b).all()):
        return None
    norms = np.sqrt(np.einsum("ij,ij->i", a, a))
    flat = norms <= 1e-12
    if flat.any():
        if (b[flat] > 1e-12).any():
            return None
        a, b, norms = a[~flat], b[~flat], norms[~flat]
    an = a / norms[:, None]
    bn = b / norms
    m = len(u_nom)
    kwargs = _SOLVER_OPTIONS.get(solver, {})
    try:
        sol = qpsolvers.solve_qp(np.eye(m), -np.asarray(u_nom, float), G=-an if len(bn) else None,
                                 h=-bn if len(bn) else None, lb=lo, ub=hi, solver=solver, **kwargs)
    except Exception:  # a solver error is an infeasible QP here, never raised
        return None
    if sol is None:
        return None
    sol = np.asarray(sol, float).reshape(m)
    if not np.isfinite(sol).all():
        return None
    if (an @ sol < bn - FEAS_TOL * (1.0 + np.abs(bn))).any() or (sol < lo - FEAS_TOL * (1.0 + np.abs(lo))).any() \
            or (sol > hi + FEAS_TOL * (1.0 + np.abs(hi))).any():
        return None
    return sol


def finalize(params, an, u_qp, feasible: bool, n: int):
    """Fault rules on the QP's result (NumPy; params: anything with u_min, u_max, fallback_u, e.g. a HostBox):
    (u (m,), FilterInfo of NumPy arrays)."""
    lo, hi = np.asarray(params.u_min), np.asarray(params.u_max)
    u_pol = np.asarray(an.u_policy)[0]
    u = np.asarray(u_qp, float) if feasible else u_pol
    if bool(an.bad_input):
        u = np.asarray(params.fallback_u, float)
    u = np.clip(np.where(np.isfinite(u), u, np.clip(np.asarray(params.fallback_u, float), lo, hi)), lo, hi)
    status = int(an.status)
    if not feasible and status in (int(Status.OK), int(Status.NO_SAFE_POLICY)):
        status = int(Status.QP_INFEASIBLE)
    k = int(an.active)
    u_nom = np.asarray(an.u_nom)
    info = FilterInfo(np.asarray(an.H), np.full((1, n), np.nan), np.asarray(an.a)[k][None].copy(),
                      np.asarray(an.lfh)[k:k + 1].copy(), np.asarray(an.safe), np.asarray(an.volume),
                      np.int64(0), np.asarray(an.u_policy), u_nom, np.float64(np.linalg.norm(u - u_nom)),
                      np.bool_(feasible), np.int64(status), np.asarray(an.rollouts), np.float64(1.0))
    return u, info


class BackupCBFFilter(HostFilter):
    """Backup CBF with the ``step(x, snapshot, u_nom)`` interface (see the module docstring).

    Args:
      spec, params: a one-policy library (the backup), as config.build_filter makes for method
        'backup_cbf' with ``backup_policy``.
      terminal_speed: terminal set {||v|| <= terminal_speed} at the rollout's end (< 0: none).
      stride: every stride-th rollout sample is constrained (the last one always).
      solver: qpsolvers solver (default daqp); with spec.qp_backend 'qpsolvers' spec.qp_solver wins.
    """

    method = "backup_cbf"

    def __init__(self, spec: FilterSpec, params: FilterParams, terminal_speed: float = -1.0, stride: int = 1,
                 solver: str = DEFAULT_SOLVER):
        if len(spec.library) != 1:
            raise ValueError(f"backup_cbf: needs exactly one policy (the backup), got {len(spec.library)} "
                             f"({list(spec.library.names)}); name it with backup_policy")
        stride = int(stride)
        if stride < 1:
            raise ValueError("backup_cbf_stride: must be >= 1")
        terminal_speed = float(terminal_speed)
        if not np.isfinite(terminal_speed):
            raise ValueError("backup_cbf_terminal_speed: must be finite")
        if terminal_speed >= 0 and not spec.model.velocity_indices:
            raise ValueError(f"backup_cbf_terminal_speed: model '{spec.model.name}' names no velocity states "
                             "(velocity_indices); use a negative value (no terminal set)")
        if spec.verify_step:
            raise ValueError("verify_step: applies to PL-CBF only (remove it for backup_cbf)")
        if spec.cbf_condition == "sampled":
            from .pl_cbf import check_sampled_alphas

            check_sampled_alphas(spec.library.names, np.asarray(params.alphas), spec.dt)
        import qpsolvers

        self.solver = spec.qp_solver if spec.qp_backend == "qpsolvers" else solver
        if self.solver not in qpsolvers.available_solvers:
            raise ValueError(f"qp_solver: '{self.solver}' is not installed (available: {qpsolvers.available_solvers})")
        self._init_host(spec, params)
        self.terminal_speed = terminal_speed
        self.stride = stride
        self.samples = sample_indices(spec.horizon_steps, stride)
        self.n_rows = len(self.samples) + (1 if terminal_speed >= 0 else 0)

        def pure(p, *inputs):
            return analyze(spec, p, StepInputs(*inputs), terminal_speed=terminal_speed, stride=stride)

        self._pure_analyze = pure
        self._analyze_packed = jax.jit(lambda *a: _pack(pure(*a)))
        self._an_layout = None

    @property
    def params(self) -> FilterParams:
        return self._params

    @params.setter
    def params(self, value: FilterParams):
        HostFilter.params.fset(self, value)
        # host copies of what the QP and finalize read every step (no device round trip per step)
        self._host = HostBox(np.asarray(self._params.u_min), np.asarray(self._params.u_max),
                             np.asarray(self._params.fallback_u))

    def reset(self) -> None:
        """Backup CBF keeps no state between steps."""

    def batched_step(self) -> BatchedStep:
        """For methods/batch.py: the analysis of one robot (pure) and, per robot on the host, its QP and the
        fault rules (``complete``, as in ``step``)."""
        spec, params, ts, stride = self.spec, self.params, self.terminal_speed, self.stride

        def pure(state, inp):
            return analyze(spec, params, inp, terminal_speed=ts, stride=stride), state

        def finish(an):
            out = [self.complete(Analysis(*(leaf[i] for leaf in an))) for i in range(len(an.H))]
            return (np.stack([u for u, _ in out]), np.asarray(an.H),
                    np.array([int(info.status) for _, info in out], np.int64))

        return BatchedStep(pure, finish=finish)

    def analyze(self, x, snapshot: Snapshot, u_nom, plan=None, path=None) -> Analysis:
        """The jitted part of a step (rows, values, status) as NumPy arrays."""
        args = self._inputs(x, snapshot, u_nom, plan, path)
        if self._an_layout is None:     # the layout recorded while the first call traces (no second trace)
            flat, self._an_layout = _first_call(self._analyze_packed, self._pure_analyze, args)
        else:
            flat = np.asarray(self._analyze_packed(*args))
        return Analysis(*[flat[a:b].reshape(shape) if dtype is None else flat[a:b].reshape(shape).astype(dtype)
                          for a, b, shape, dtype in self._an_layout])

    def solve(self, an: Analysis):
        """The host QP of an Analysis: (u_qp or None)."""
        if bool(an.bad_input):
            return None
        return solve_rows(an.u_nom, an.a, an.b, self._host.u_min, self._host.u_max, self.solver)

    def complete(self, an: Analysis):
        """The host part of a step: the QP of an Analysis and the fault rules, (u (m,), FilterInfo)."""
        sol = self.solve(an)
        feasible = sol is not None
        return finalize(self._host, an, sol if feasible else np.zeros(self.m), feasible, self.n)

    def step(self, x, snapshot: Snapshot, u_nom, plan=None, path=None):
        """Filter one nominal command. Returns (u (m,) np.ndarray, FilterInfo of np arrays)."""
        return self.complete(self.analyze(x, snapshot, u_nom, plan, path))
