"""Closed loops of many initial states at once: a method's pure step vmapped over a batch of states.

``batched_step(filt, snapshot)`` turns any method object that exposes the hook ``batched_step()``
(methods/contract.py: PL-CBF, PCBF, MPS, gatekeeper, Backup CBF; not MI-MPC, whose MIP is solved on the
host one state at a time) into one function

    step(state, X (B, n), U_nom (B, m)) -> (U (B, m), H (B, P), status (B,), state)

that filters B independent robots sharing one perception snapshot in one call: the hook's pure step of
one robot is jitted and vmapped, a method state (gatekeeper's commitment) is carried per robot, and a
host part (Backup CBF's QP, one per robot: the same code as the node's step) runs on the stacked outputs.
``run_batch`` drives B closed loops with a batched nominal and world, recording what the Fig. 1
experiment needs (certificate at t = 0, collision, lost certificate, trajectories).
"""
from __future__ import annotations

from typing import Callable, NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.status import Status
from . import METHODS, method_class
from .contract import StepInputs


def batched_methods() -> tuple:
    """The method names whose class exposes the batched-step hook."""
    return tuple(m for m in METHODS if hasattr(method_class(m), "batched_step"))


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


class PerRobot(NamedTuple):
    """Inputs that differ per robot (a leading batch axis B): snapshot leaves (B, M, 7), (B, M), (B,);
    path (B, max_path, d) and path_len (B,) (each robot's nominal path padded as the method's step pads it)."""

    snapshot: object
    path: jnp.ndarray
    path_len: jnp.ndarray


def batched_step(filt, snapshot=None):
    """(initial_state(B), step) for the method object ``filt``.

    With ``snapshot`` the batch shares it (and has no nominal path): ``step(state, X, U)``. Without,
    every robot has its own: ``step(state, X, U, PerRobot(...))``. Either way it returns
    (U (B, m), H (B, P), status (B,), state).
    """
    if not hasattr(filt, "batched_step"):
        raise ValueError(f"method: '{getattr(filt, 'method', type(filt).__name__)}' has no batched step "
                         f"(batched: {list(batched_methods())})")
    hook = filt.batched_step()
    spec = filt.spec
    shared = snapshot is not None
    no_plan = jnp.asarray(-1, jnp.int32)

    def one(state, x, u, snap, path, path_len):
        plan = jnp.zeros((spec.max_plan,) + u.shape, u.dtype).at[0].set(u)      # row 0 = the nominal
        out, state = hook.pure(state, StepInputs(x, snap, u, plan, no_plan, path, path_len))
        if hook.finish is None:
            u_f, info = out
            out = (u_f, info.H, info.status)
        return out, state

    per_robot = None if shared else 0
    fn = jax.jit(jax.vmap(one, in_axes=(0, 0, 0, per_robot, per_robot, per_robot)))
    if shared:
        d = len(spec.model.position_indices)
        common = (jax.tree_util.tree_map(jnp.asarray, snapshot), jnp.zeros((spec.max_path, d)),
                  jnp.asarray(0, jnp.int32))

    def step(state, X, U, per=None):
        extra = common if shared else (jax.tree_util.tree_map(jnp.asarray, per.snapshot), jnp.asarray(per.path),
                                       jnp.asarray(per.path_len, jnp.int32))
        out, state = fn(state, X, U, *extra)
        if hook.finish is None:
            u_f, H, status = out
            return u_f, H, status, state
        return (*hook.finish(jax.device_get(out)), state)

    return hook.init, step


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
