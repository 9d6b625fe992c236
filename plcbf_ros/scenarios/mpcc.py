"""Model Predictive Contouring Control (Lam, Manzie, Good 2010) for the straight highway.

The nominal planner of the highway scenario (paper Sec. VI-B). It tracks the centre line of the lane
the car is in now (nearest lane centre to py, re-chosen every call), knows nothing about obstacles,
and predicts with the friction estimate ``mu`` it is given.

Path and errors. The lane is the line y = y_lane parametrised by the progress theta (x-direction):
  e_c = py - y_lane (contouring, lateral),  e_l = px - theta (lag),  theta_{k+1} = theta_k + dt v_theta,
with theta_0 = px_0 (projection of the car onto the lane) and the virtual input v_theta in [0, V_max].

Cost (N = horizon stages, states x_1..x_N, inputs u_0..u_{N-1}, u = [delta_dot, tau_dot, v_theta]):
  J = sum_{k=1..N} [ q_c e_c,k^2 + q_l e_l,k^2 + q_v (V_k - v_ref)^2 + q_r r_k^2 ]
    + sum_{k=0..N-1} [ -q_p v_theta,k + sum_i R_i ((u_k,i - u_{k-1,i}) / s_i)^2 ]
u_{-1} is the previous command. Scaling s = [1 rad/s, tau_rate_max N m/s, 1 m/s]: the steering-rate
and progress-speed increments are penalised in SI units, the torque-rate increment as a fraction of
the torque-rate limit (raw N m/s with R = 0.5 would dominate everything). The QP itself is solved in
scaled variables (tau / tau_max, tau_dot / tau_rate_max; others SI) so all entries are O(1).

Constraints: x_0 = measured state; x_{k+1} = A_k x_k + B_k u_k + c_k (RK4 over dt with the input held,
linearised by jax.jacfwd, one jitted vmapped call for all stages); |delta_dot| <= 50 deg/s,
|tau_dot| <= 8000 N m/s, |delta| <= 20 deg, |tau| <= 4000 N m, 0 <= V <= 20, 0 <= v_theta <= V_max.

Solver: real-time iteration. Each call linearises along the previous solution shifted by one step
(x_0 replaced by the measurement; cold start: constant speed straight ahead), updates ONE persistent
OSQP problem with a fixed sparsity pattern (q, l, u, Ax; P is constant), warm-starts it with the
shifted primal and solves ``sqp_iterations`` times (re-linearising about the last QP solution).
Positions are expressed relative to the current px so the numbers stay small. If OSQP raises, does
not report solved, or returns non-finite values, a lane-keeping feedback law is used instead,
``last_status`` says 'fallback: ...' and the next call cold-starts; command() never raises.

Behaviour (measured): the progress reward pulls theta ahead of the car, so the steady speed is
v_ref + 0.2 m/s. On ice (mu = 0.25) it is stable near the lane centre at v_ref, but large offsets
combined with hard acceleration (e.g. 1.5 m off at 5 m/s) can spin the car: the linearised Fiala
model does not see the rear tire's lateral grip vanishing under full traction torque.
"""
from __future__ import annotations

import dataclasses
import functools
import time

import jax
import jax.numpy as jnp
import numpy as np
import osqp
import scipy.sparse as sp

from ..models import Env
from ..models.vehicle import VehicleParams, vehicle

NX, NU = 9, 3            # vehicle state + theta; [delta_dot, tau_dot, v_theta]
PX, PY, PSI, R, BETA, V, DELTA, TAU, TH = range(9)
_OK = (osqp.SolverStatus.OSQP_SOLVED, osqp.SolverStatus.OSQP_SOLVED_INACCURATE)


def _linearizer(params: VehicleParams, dt: float, sx: np.ndarray, su: np.ndarray, a_idx, b_idx):
    """Jitted (Xbar (N, 9), Ubar (N, 3), mu) -> (A, B values on the fixed pattern (N, nnz), c (N, 9)).

    Xbar, Ubar are physical; the outputs are for the scaled variables z = x / sx, w = u / su:
    z_{k+1} = (sx^-1 A sx) z_k + (sx^-1 B su) w_k + c / sx.
    One jitted function per distinct (params, dt, scalings, pattern), shared by every planner that has
    them: an evaluation makes a planner per trial, and compiling it again each time cost ~3 s a trial.
    """
    key = (params, float(dt), tuple(np.asarray(sx, float)), tuple(np.asarray(su, float)),
           tuple(tuple(np.asarray(i).tolist()) for i in a_idx), tuple(tuple(np.asarray(i).tolist()) for i in b_idx))
    return _shared_linearizer(*key)


@functools.lru_cache(maxsize=16)
def _shared_linearizer(params: VehicleParams, dt: float, sx: tuple, su: tuple, a_idx: tuple, b_idx: tuple):
    model = vehicle(params)
    sx, su = np.asarray(sx), np.asarray(su)
    a_idx, b_idx = tuple(np.asarray(i, int) for i in a_idx), tuple(np.asarray(i, int) for i in b_idx)

    def step(x, u, mu):                       # RK4 of the augmented model, input held over dt
        env = Env(mu=mu)

        def xdot(z):
            return jnp.concatenate([model.xdot(z[:8], u[:2], env), u[2:3]])

        k1 = xdot(x)
        k2 = xdot(x + 0.5 * dt * k1)
        k3 = xdot(x + 0.5 * dt * k2)
        k4 = xdot(x + dt * k3)
        return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)

    def one(xb, ub, mu):
        A, B = jax.jacfwd(step, argnums=(0, 1))(xb, ub, mu)
        c = step(xb, ub, mu) - A @ xb - B @ ub
        As = A * sx[None, :] / sx[:, None]
        Bs = B * su[None, :] / sx[:, None]
        return jnp.concatenate([As[a_idx], Bs[b_idx]]), c / sx

    return jax.jit(jax.vmap(one, in_axes=(0, 0, None)))


@dataclasses.dataclass
class MPCCPlanner:
    """MPCC lane-centre tracker; ``command(x, t, mu) -> u`` (2,).

    After each call: ``plan`` (horizon, 2) planned [delta_dot, tau_dot] from now (row 0 = command),
    ``predicted`` (horizon + 1, 8) the QP's predicted states (None after a fallback), ``solve_ms``,
    ``last_status`` (OSQP status string, or 'fallback: <reason>').
    """

    v_ref: float = 10.0
    horizon: int = 30
    dt: float = 0.05
    q_contour: float = 30.0
    q_lag: float = 1.0
    q_progress: float = 20.0
    q_speed: float = 50.0
    q_yaw_rate: float = 80.0
    r_rate: tuple = (300.0, 0.5, 0.1)     # on increments of [delta_dot, tau_dot / tau_rate_max, v_theta]
    lane_width: float = 4.0
    n_lanes: int = 3
    sqp_iterations: int = 1
    params: VehicleParams = dataclasses.field(default_factory=VehicleParams)
    osqp_settings: dict = dataclasses.field(default_factory=lambda: dict(
        eps_abs=1e-4, eps_rel=1e-4, max_iter=1000, polishing=False, warm_starting=True, verbose=False))

    def __post_init__(self):
        p, N = self.params, self.horizon
        self.lanes = self.lane_width * (np.arange(self.n_lanes) - (self.n_lanes - 1) / 2.0)
        self.u_lo = np.array([-p.delta_rate_max, -p.tau_rate_max])
        self.u_hi = -self.u_lo
        self._sx = np.ones(NX); self._sx[TAU] = p.tau_max
        self._su = np.array([1.0, p.tau_rate_max, 1.0])
        a_mask = np.zeros((NX, NX), bool); a_mask[:8, :8] = True; a_mask[TH, TH] = True
        b_mask = np.zeros((NX, NU), bool); b_mask[:8, :2] = True; b_mask[TH, 2] = True
        a_idx, b_idx = np.nonzero(a_mask), np.nonzero(b_mask)
        self._lin = _linearizer(p, self.dt, self._sx, self._su, a_idx, b_idx)
        self._nvar = nz = (N + 1) * NX + N * NU
        xi = lambda k: k * NX                       # noqa: E731  offset of z_k
        ui = lambda k: (N + 1) * NX + k * NU        # noqa: E731  offset of w_k
        # Constraint matrix, fixed pattern: rows [dynamics (N*NX); identity (nz)].
        rows, cols = [], []
        for k in range(N):
            r0 = k * NX
            rows += [r0 + a_idx[0], r0 + b_idx[0]]
            cols += [xi(k) + a_idx[1], ui(k) + b_idx[1]]
        rows += [np.arange(N * NX), N * NX + np.arange(nz)]
        cols += [NX + np.arange(N * NX), np.arange(nz)]
        rows, cols = np.concatenate(rows), np.concatenate(cols)
        self._Ax_fixed = np.concatenate([-np.ones(N * NX), np.ones(nz)])
        order = sp.coo_matrix((np.arange(1.0, len(rows) + 1), (rows, cols)), shape=(N * NX + nz, nz)).tocsc()
        self._perm = order.data.astype(int) - 1        # csc position -> coo entry
        self._A_pattern = order
        # Constant Hessian (upper triangle) and the state-cost structure.
        w = {PY: self.q_contour, V: self.q_speed, R: self.q_yaw_rate}
        P = sp.lil_matrix((nz, nz))
        for k in range(1, N + 1):
            for i, qi in w.items():
                P[xi(k) + i, xi(k) + i] = 2 * qi
            P[xi(k) + PX, xi(k) + PX] = P[xi(k) + TH, xi(k) + TH] = 2 * self.q_lag
            P[xi(k) + PX, xi(k) + TH] = P[xi(k) + TH, xi(k) + PX] = -2 * self.q_lag
        Rr = np.asarray(self.r_rate, float)
        for k in range(N):
            for i in range(NU):
                P[ui(k) + i, ui(k) + i] = 2 * Rr[i] * (2 if k < N - 1 else 1)
                if k > 0:
                    P[ui(k) + i, ui(k - 1) + i] = P[ui(k - 1) + i, ui(k) + i] = -2 * Rr[i]
        P = P.tocsc() + 1e-8 * sp.eye(nz, format="csc")
        self._P = sp.triu(P, format="csc")
        self._xi, self._ui, self._Rr = xi, ui, Rr
        lo = np.full((N + 1, NX), -np.inf); hi = -lo.copy()
        lo[:, DELTA], hi[:, DELTA] = -p.delta_max, p.delta_max
        lo[:, TAU], hi[:, TAU] = -1.0, 1.0                      # scaled: tau / tau_max
        lo[:, V], hi[:, V] = 0.0, p.V_max
        ulo = np.tile([-p.delta_rate_max, -1.0, 0.0], (N, 1)); uhi = np.tile([p.delta_rate_max, 1.0, p.V_max], (N, 1))
        self._blo = np.concatenate([lo.ravel(), ulo.ravel()])
        self._bhi = np.concatenate([hi.ravel(), uhi.ravel()])
        self._solver = None
        self.reset()

    # ------------------------------------------------------------------------------------------
    def reset(self) -> None:
        """Forget the previous solution (next call cold-starts) and the previous command."""
        self._X = self._U = None
        self._u_prev = None
        self.plan = np.zeros((self.horizon, 2))
        self.predicted = None
        self.solve_ms = 0.0
        self.last_status = "reset"

    def lane_center(self, py: float) -> float:
        return float(self.lanes[np.argmin(np.abs(self.lanes - py))])

    def _setup(self, q, l, u, Ax):
        A = self._A_pattern.copy(); A.data = Ax
        self._solver = osqp.OSQP()
        self._solver.setup(self._P, q, A, l, u, **self.osqp_settings)

    def _cold_guess(self, xa):
        N, dt = self.horizon, self.dt
        k = np.arange(N + 1)[:, None]
        X = np.tile(xa, (N + 1, 1)); X[:, R] = X[:, BETA] = 0.0
        X[:, PX:PY + 1] = xa[PX:PY + 1] + k * dt * xa[V] * np.array([np.cos(xa[PSI]), np.sin(xa[PSI])])
        X[:, TH] = xa[PX] + k[:, 0] * dt * xa[V]
        X[0] = xa
        U = np.zeros((N, NU)); U[:, 2] = xa[V]
        return X, U

    def _qp_vectors(self, x0s, y_lane, w_prev):
        N, nz = self.horizon, self._nvar
        q = np.zeros(nz)
        for k in range(1, N + 1):
            q[self._xi(k) + PY] = -2 * self.q_contour * y_lane
            q[self._xi(k) + V] = -2 * self.q_speed * self.v_ref
        q[self._ui(0):self._ui(0) + NU] += -2 * self._Rr * w_prev
        q[self._ui(0) + 2::NU] -= self.q_progress
        lb, ub = self._blo.copy(), self._bhi.copy()
        lb[:NX] = ub[:NX] = x0s
        return q, lb, ub

    def _solve(self, x, mu):
        N, sx, su = self.horizon, self._sx, self._su
        org = np.zeros(NX); org[PX] = org[TH] = x[PX]                  # relative coordinates
        xa = np.append(x, x[PX]) - org
        if self._X is None:
            X, U = self._cold_guess(xa)
        else:
            X, U = self._X - org, self._U.copy()
        X[0] = xa
        y_lane = self.lane_center(x[PY])
        w_prev = (self._u_prev if self._u_prev is not None else np.array([0.0, 0.0, x[V]])) / su
        q, lb, ub = self._qp_vectors(xa / sx, y_lane, w_prev)
        for _ in range(max(1, int(self.sqp_iterations))):
            vals, c = self._lin(jnp.asarray(X[:N]), jnp.asarray(U), jnp.asarray(float(mu)))
            vals, c = np.asarray(vals), np.asarray(c)
            Ax = np.concatenate([vals.ravel(), self._Ax_fixed])[self._perm]
            l = np.concatenate([-c.ravel(), lb]); u = np.concatenate([-c.ravel(), ub])
            if not (np.all(np.isfinite(Ax)) and np.all(np.isfinite(c))):
                raise FloatingPointError("non-finite linearisation")
            if self._solver is None:
                self._setup(q, l, u, Ax)
            else:
                self._solver.update(q=q, l=l, u=u, Ax=Ax)
            self._solver.warm_start(x=np.concatenate([(X / sx).ravel(), (U / su).ravel()]))
            res = self._solver.solve(raise_error=False)
            if res.info.status_val not in _OK:
                raise RuntimeError(f"osqp status '{res.info.status}'")
            z = np.asarray(res.x, float)
            if not np.all(np.isfinite(z)):
                raise FloatingPointError("non-finite osqp solution")
            X = z[:(N + 1) * NX].reshape(N + 1, NX) * sx
            U = z[(N + 1) * NX:].reshape(N, NU) * su
        return X + org, U, res.info.status

    def _fallback(self, x, y_lane):
        """Lane keeping: steer toward the lane centre, hold v_ref (rates clipped to the box)."""
        p = self.params
        delta_des = np.clip(-0.05 * (x[PY] - y_lane) - 0.5 * x[PSI] - 0.1 * x[R], -p.delta_max, p.delta_max)
        tau_des = np.clip(1500.0 * (self.v_ref - x[V]), -p.tau_max, p.tau_max)
        u = np.array([5.0 * (delta_des - x[DELTA]), 5.0 * (tau_des - x[TAU])])
        return np.clip(np.nan_to_num(u), self.u_lo, self.u_hi)

    def command(self, x, t: float = 0.0, mu: float = 1.0) -> np.ndarray:
        """First planned input [delta_dot, tau_dot] (clipped to the box); updates plan, solve_ms, last_status."""
        t0 = time.perf_counter()
        x = np.asarray(x, float).reshape(-1)
        try:
            X, U, status = self._solve(x, mu)
            plan = np.clip(U[:, :2], self.u_lo, self.u_hi)
            self._X = np.vstack([X[1:], X[-1:]])                      # shift for the next call
            self._U = np.vstack([U[1:], U[-1:]])
            self._u_prev = np.append(plan[0], U[0, 2])
            self.predicted = X[:, :8]
            self.last_status = str(status)
        except Exception as exc:  # noqa: BLE001  never raise from the control loop
            u = self._fallback(x, self.lane_center(x[PY]) if np.isfinite(x[PY]) else 0.0)
            plan = np.tile(u, (self.horizon, 1))
            self._X = self._U = self.predicted = None
            self._u_prev = np.array([u[0], u[1], max(x[V], 0.0) if np.isfinite(x[V]) else 0.0])
            self.last_status = f"fallback: {type(exc).__name__}: {exc}"
        self.plan = plan
        self.solve_ms = (time.perf_counter() - t0) * 1e3
        return plan[0].copy()
