"""Control-affine models, x_dot = f(x, env) + g(x, env) u (paper eq. 1).

A model is data plus pure functions. ``env`` is the perceived operating condition
(currently the friction estimate ``mu``) so that dynamics that depend on perception,
such as the highway vehicle's tire forces, take it as a traced argument.
"""
from __future__ import annotations

import dataclasses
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
      linear: optional (A, B) NumPy matrices when the model is linear, x' = A x + B u (f = A x,
        g = B); enables the exact zero-order-hold integrator ('exact').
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
    linear: tuple | None = dataclasses.field(default=None, compare=False, repr=False)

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


def double_integrator(a_max: float = 0.5) -> ControlAffineModel:
    """Planar double integrator p_dot = v, v_dot = u, |u_i| <= a_max (paper eq. 21)."""
    if not a_max > 0:
        raise ValueError("double_integrator: a_max must be > 0")

    def f(x, env):
        return jnp.concatenate([x[2:4], jnp.zeros(2, dtype=x.dtype)])

    def g(x, env):
        return jnp.concatenate([jnp.zeros((2, 2)), jnp.eye(2)]).astype(x.dtype)

    return ControlAffineModel(
        name="double_integrator",
        state_names=("px", "py", "vx", "vy"),
        input_names=("ax", "ay"),
        f=f,
        g=g,
        u_min=(-a_max, -a_max),
        u_max=(a_max, a_max),
        position_indices=(0, 1),
    )


def _vehicle(**params):
    from .vehicle import vehicle

    return vehicle(**params)


def _quadrotor(**params):
    from .quadrotor import quadrotor

    return quadrotor(**params)


MODELS: dict = {"double_integrator": double_integrator, "vehicle": _vehicle, "quadrotor": _quadrotor}


def make_model(name: str, **params) -> ControlAffineModel:
    """Build a registered model by name; unknown names raise a ValueError naming the key."""
    if name not in MODELS:
        raise ValueError(f"model: unknown model '{name}' (known: {sorted(MODELS)})")
    try:
        model = MODELS[name](**params)
    except TypeError as exc:
        raise ValueError(f"model.{name}: bad parameters {sorted(params)}: {exc}") from None
    model.check()
    return model

