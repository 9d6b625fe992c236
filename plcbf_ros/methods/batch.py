"""Closed loops of many initial states at once: the method's pure step vmapped over a batch of states.

``batched_step(filt, snapshot)`` turns any method built by ``plcbf_ros.methods.build`` (except MI-MPC,
whose MIP is solved on the host one state at a time) into one function

    step(state, X (B, n), U_nom (B, m)) -> (U (B, m), H (B, P), status (B,), state)

that filters B independent robots sharing one perception snapshot in one call: PL-CBF, PCBF and MPS
are pure, so their step is jitted and vmapped; gatekeeper's commitment (GatekeeperState) is carried per
robot; Backup CBF's rows are computed for the whole batch in one vmapped call and its QPs solved on
the host, one per robot (backup_cbf.solve_rows and finalize: the same code as the node's step).
``run_batch`` drives B closed loops with a batched nominal and world, recording what the Fig. 1
experiment needs (certificate at t = 0, collision, lost certificate, trajectories).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.status import Status

BATCHED_METHODS = ("pl_cbf", "pcbf", "mps", "gatekeeper", "backup_cbf")


class BatchResult(NamedTuple):
    """B closed loops of T steps.

    states (B, T + 1, n); H0 (B, P): H_T of every policy row at t = 0; certified0 (B,): any H0 > 0 (the
    filter's certificate at the initial state); collided (B,): the true clearance went negative;
    lost (B,): at some step before a collision the filter had no certificate (every H <= 0);
    min_clearance (B,); status0 (B,): the filter's status code at t = 0.
    """

    states: np.ndarray
    H0: np.ndarray
    certified0: np.ndarray
    collided: np.ndarray
    lost: np.ndarray
    min_clearance: np.ndarray
    status0: np.ndarray


def _plan(spec, U):
    """(B, max_plan, m) plans with row 0 = the nominal command (plan_len -1: 'no plan')."""
    B, m = U.shape
    return jnp.zeros((B, spec.max_plan, m), U.dtype).at[:, 0].set(U)


class PerRobot(NamedTuple):
    """Inputs that differ per robot (a leading batch axis B): snapshot leaves (B, M, 7), (B, M), (B,);
    path (B, max_path, d) and path_len (B,) (HostFilter._path_arrays of each robot's nominal path)."""

    snapshot: object
    path: jnp.ndarray
    path_len: jnp.ndarray


def batched_step(filt, snapshot=None):
    """(initial_state(B), step) for the method object ``filt``.

    With ``snapshot`` the batch shares it (and has no nominal path): ``step(state, X, U)``. Without,
    every robot has its own: ``step(state, X, U, PerRobot(...))``. Either way it returns
    (U (B, m), H (B, P), status (B,), state).
    """
    method = getattr(filt, "method", "pl_cbf")
    if method not in BATCHED_METHODS:
        raise ValueError(f"method: '{method}' has no batched step (batched: {list(BATCHED_METHODS)})")
    spec, params = filt.spec, filt.params
    d = len(spec.model.position_indices)
    shared = snapshot is not None
    if shared:
        snap0 = jax.tree_util.tree_map(jnp.asarray, snapshot)
        path0, len0 = jnp.zeros((spec.max_path, d)), jnp.asarray(0, jnp.int32)
    no_plan = jnp.asarray(-1, jnp.int32)

    def vmapped(fn, n_state):
        """jit(vmap(fn(*state, x, u, plan, snap, path, path_len))) with the right axes per mode."""
        if shared:
            f = jax.vmap(lambda *a: fn(*a, snap0, path0, len0))
            return jax.jit(lambda *a: f(*a[: n_state + 3]))
        return jax.jit(jax.vmap(fn))

    def extra(per):
        return () if shared else (jax.tree_util.tree_map(jnp.asarray, per.snapshot), jnp.asarray(per.path),
                                  jnp.asarray(per.path_len, jnp.int32))

    if method in ("pl_cbf", "pcbf") and spec.uncertified_selection == "latest_violation":
        if spec.qp_backend != "closed_form":
            raise ValueError("qp_backend: the batched step needs 'closed_form'")
        from . import pl_cbf

        def one_pl(prev, x, u, pl, snap, path, path_len):
            u_f, info, st = pl_cbf.pure_step_with_state(spec, params, pl_cbf.PLCBFState(prev), x, snap, u, pl,
                                                        no_plan, path, path_len)
            return u_f, info.H, info.status, st.previous

        fn_pl = vmapped(one_pl, 1)

        def step_pl(state, X, U, per=None):
            return fn_pl(state, X, U, _plan(spec, U), *extra(per))

        return (lambda B: jnp.full(B, -1, jnp.int32)), step_pl

    if method in ("pl_cbf", "pcbf", "mps"):
        if method != "mps" and spec.qp_backend != "closed_form":
            raise ValueError("qp_backend: the batched step needs 'closed_form'")
        from . import mps, pl_cbf

        pure_step = (mps if method == "mps" else pl_cbf).pure_step

        def one(x, u, pl, snap, path, path_len):
            u_f, info = pure_step(spec, params, x, snap, u, pl, no_plan, path, path_len)
            return u_f, info.H, info.status

        fn = vmapped(one, 0)

        def step(state, X, U, per=None):
            u_f, H, status = fn(X, U, _plan(spec, U), *extra(per))
            return u_f, H, status, state

        return (lambda B: None), step

    if method == "gatekeeper":
        from . import gatekeeper

        D, K = filt.switch_steps, filt.candidates

        def one_gk(st, x, u, pl, snap, path, path_len):
            u_f, info, st = gatekeeper.pure_step(spec, params, D, K, st, x, snap, u, pl, no_plan, path, path_len)
            return u_f, info.H, info.status, st

        fn_gk = vmapped(one_gk, 1)

        def init(B):
            return gatekeeper.GatekeeperState(jnp.zeros(B, jnp.int32), jnp.zeros((B, D * K, spec.model.m)))

        def step_gk(state, X, U, per=None):
            return fn_gk(state, X, U, _plan(spec, U), *extra(per))

        return init, step_gk

    from . import backup_cbf

    ts, stride = filt.terminal_speed, filt.stride

    def rows(x, u, pl, snap, path, path_len):
        return backup_cbf.analyze(spec, ts, stride, params, x, snap, u, pl, no_plan, path, path_len)

    fn_rows = vmapped(rows, 0)
    host = filt._host

    def step_bc(state, X, U, per=None):
        an = jax.device_get(fn_rows(X, U, _plan(spec, U), *extra(per)))
        out_u, out_s = np.empty(np.shape(U)), np.empty(len(U), np.int64)
        for i in range(len(U)):
            an_i = backup_cbf.Analysis(*(leaf[i] for leaf in an))
            sol = filt.solve(an_i)
            feasible = sol is not None
            out_u[i], info = backup_cbf.finalize(host, an_i, sol if feasible else np.zeros(spec.model.m), feasible,
                                                 spec.model.n)
            out_s[i] = int(info.status)
        return out_u, np.asarray(an.H), out_s, state

    return (lambda B: None), step_bc


def run_batch(filt, snapshot, X0, nominal: Callable, world_step: Callable, clearance: Callable,
              steps: int) -> BatchResult:
    """Closed loops of every row of X0 (B, n) for ``steps`` control steps.

    nominal(X) -> U_nom (B, m); world_step(X, U) -> X (the true dynamics over one control period);
    clearance(X) -> (B,) true surface distance (< 0: collision). A robot that collided is frozen (its
    later steps are not simulated further: the outcome is decided); its lost flag counts steps before.
    """
    X = np.asarray(X0, float)
    B = X.shape[0]
    init, step = batched_step(filt, snapshot)
    state = init(B)
    states = [X.copy()]
    clear = np.asarray(clearance(X), float)
    collided = clear < 0
    min_clear = clear.copy()
    lost = np.zeros(B, bool)
    H0 = status0 = None
    for k in range(steps):
        U_nom = np.asarray(nominal(X), float)
        U, H, status, state = step(state, jnp.asarray(X), jnp.asarray(U_nom))
        H, status = np.asarray(H), np.asarray(status)
        if k == 0:
            H0, status0 = H.copy(), status.copy()
        lost |= ~collided & ~np.any(H > 0, axis=1)
        X_next = np.asarray(world_step(X, np.asarray(U, float)), float)
        X = np.where(collided[:, None], X, X_next)
        clear = np.asarray(clearance(X), float)
        min_clear = np.minimum(min_clear, clear)
        collided |= clear < 0
        states.append(X.copy())
    if H0 is None:
        raise ValueError("steps: must be >= 1")
    bad = ~np.isin(status0, [int(Status.OK), int(Status.NO_SAFE_POLICY), int(Status.QP_INFEASIBLE)])
    if bad.any():
        raise RuntimeError(f"batched closed loop: input faults at t = 0 (status {sorted(set(status0[bad]))})")
    return BatchResult(np.stack(states, axis=1), H0, np.any(H0 > 0, axis=1), collided, lost, min_clear, status0)
