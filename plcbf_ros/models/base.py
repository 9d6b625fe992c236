"""The model interface: control-affine x_dot = f(x, env) + g(x, env) u (paper eq. 1).

A model is data plus pure functions. ``env`` is the perceived operating condition
(currently the friction estimate ``mu``) so that dynamics that depend on perception,
such as the highway vehicle's tire forces, take it as a traced argument.
"""
from __future__ import annotations

import dataclasses
import functools
from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np


class Env(NamedTuple):
    """Operating condition seen by the dynamics. ``mu``: road friction estimate (scalar)."""

    mu: jnp.ndarray


def default_env() -> Env:
    return Env(mu=jnp.asarray(1.0))


def _identity_projection(x):
    return x


@dataclasses.dataclass(frozen=True)
class ControlAffineModel:
    """A control-affine system with a box input set U = [u_min, u_max] (paper eq. 1).

    Attributes:
      name: registry name.
      state_names: n names, the order of the state vector (and of JointState names).
      input_names: m names, the order of the command vector.
      f: drift, (x (n,), env) -> (n,).
      g: input matrix, (x (n,), env) -> (n, m).
      u_min, u_max: input box, tuples of m floats.
      position_indices: indices of the position coordinates in x (2 for planar, 3 for 3-D);
        obstacles and half-planes act on these.
      project: applied after every integration step to keep states in their physical range
        (e.g. saturated actuator states); identity by default.
      velocity_indices: indices of the velocity states (speed-based terminal sets of backup_cbf; the
        vehicle's single speed state V, the planar or 3-D velocity of the others); () if none.
      linear: optional (A, B) NumPy matrices when the model is linear, x' = A x + B u (f = A x,
        g = B); enables the exact zero-order-hold integrator ('exact').
      translation_invariant: True when the dynamics and every policy registered for the model read the
        position coordinates only through differences (with the obstacles, the nominal path, the
        walls): the float32 rollout (rollout_dtype) then runs in a frame centred on the start position,
        so that the positions keep float32's relative precision near the robot.
    """

    name: str
    state_names: tuple
    input_names: tuple
    f: Callable
    g: Callable
    u_min: tuple
    u_max: tuple
    position_indices: tuple
    project: Callable = _identity_projection
    velocity_indices: tuple = ()
    linear: tuple | None = dataclasses.field(default=None, compare=False, repr=False)
    translation_invariant: bool = False

    @property
    def n(self) -> int:
        return len(self.state_names)

    @property
    def m(self) -> int:
        return len(self.input_names)

    def xdot(self, x, u, env):
        """x_dot = f(x) + g(x) u."""
        return self.f(x, env) + self.g(x, env) @ u

    def check(self) -> None:
        """Eager validation of shapes before anything is traced (raises ValueError)."""
        if len(self.u_min) != self.m or len(self.u_max) != self.m:
            raise ValueError(f"model '{self.name}': u_min/u_max must have {self.m} entries")
        if np.any(np.asarray(self.u_min) > np.asarray(self.u_max)):
            raise ValueError(f"model '{self.name}': u_min > u_max")
        x0 = jnp.zeros(self.n)
        env = default_env()
        if self.f(x0, env).shape != (self.n,):
            raise ValueError(f"model '{self.name}': f(x) must have shape ({self.n},)")
        if self.g(x0, env).shape != (self.n, self.m):
            raise ValueError(f"model '{self.name}': g(x) must have shape ({self.n}, {self.m})")
        if not 2 <= len(self.position_indices) <= 3:
            raise ValueError(f"model '{self.name}': position_indices must name 2 or 3 states")


@functools.lru_cache(maxsize=32)
def _zoh_cached(A_bytes, B_bytes, n, m, dt):
    from scipy.linalg import expm

    A = np.frombuffer(A_bytes).reshape(n, n)
    B = np.frombuffer(B_bytes).reshape(n, m)
    M = np.zeros((n + m, n + m))
    M[:n, :n], M[:n, n:] = A * dt, B * dt
    E = expm(M)
    return E[:n, :n].copy(), E[:n, n:].copy()


def zoh_matrices(A, B, dt: float):
    """Exact zero-order-hold discretisation: x_{k+1} = Ad x_k + Bd u_k for u held over dt.

    [[Ad, Bd], [0, I]] = expm([[A, B], [0, 0]] dt) (Van Loan); cached per (A, B, dt).
    """
    A = np.ascontiguousarray(A, dtype=np.float64)
    B = np.ascontiguousarray(B, dtype=np.float64)
    return _zoh_cached(A.tobytes(), B.tobytes(), A.shape[0], B.shape[1], float(dt))

