"""Linearised 12-state quadrotor about hover (paper Sec. VI-C, eq. 26), motor-force inputs.

State (the paper's order; JointState names):
  x = [x, y, z, vx, vy, vz, phi, theta, psi, p, q, r]
Input: the four motor-force deviations from hover u = [u1, u2, u3, u4] in N, each in
[-u_max, u_max] (u_max = 10 N: (m g + 4 u_max) / (m g) = (29.4 + 40) / 29.4 = 2.36, the paper's
thrust-to-weight ratio). Motor forces, not the paper's wrench, are the input because their limits are
the box U that the volume (eq. 12) and the QP (eq. 13) need.

The paper's wrench is a fixed linear map of u (B2, with arm L and yaw-torque coefficient nu):
  f_z - m g = u1 + u2 + u3 + u4,    tau_phi = u1 - u3,    tau_theta = u2 - u4,
  tau_psi = nu (u1 - u2 + u3 - u4)
so that the paper's equations of motion read
  x'' = g theta,  y'' = -g phi,  z'' = (f_z - m g) / m,
  phi'' = (L / Ix) tau_phi,  theta'' = (L / Iy) tau_theta,  psi'' = tau_psi / Iz.
(The research code writes the same map as a torque L (u1 - u3); the paper's L / Ix factor makes
tau_phi a force difference.) The system is linear, x' = A x + B u, with A^4 = 0 (position <- velocity
<- angle <- rate), so the zero-order-hold discretisation is exact and cheap (``zoh_matrices``).
"""
from __future__ import annotations

import dataclasses
import jax.numpy as jnp
import numpy as np

from .base import ControlAffineModel

STATE_NAMES = ("x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r")
INPUT_NAMES = ("u1", "u2", "u3", "u4")
IX, IY, IZ = 0, 1, 2
IVX, IVY, IVZ = 3, 4, 5
IPHI, ITHETA, IPSI = 6, 7, 8
IP, IQ, IR = 9, 10, 11


@dataclasses.dataclass(frozen=True)
class QuadrotorParams:
    """Airframe of the paper's experiment (research-code values). nu: yaw torque per N of motor force."""

    mass: float = 3.0
    Ix: float = 0.5
    Iy: float = 0.5
    Iz: float = 0.5
    arm: float = 0.3
    nu: float = 0.1
    g: float = 9.8
    u_max: float = 10.0

    def check(self):
        for name in ("mass", "Ix", "Iy", "Iz", "arm", "nu", "g", "u_max"):
            if not getattr(self, name) > 0:
                raise ValueError(f"model_params.{name}: must be > 0, got {getattr(self, name)}")


def wrench_matrix(p: QuadrotorParams = QuadrotorParams()) -> np.ndarray:
    """B2: u -> [F, tau_theta_torque, tau_phi_torque, tau_psi] = [sum u, L (u2 - u4), L (u1 - u3), nu (u1 - u2 + u3 - u4)]."""
    L, nu = p.arm, p.nu
    return np.array([[1.0, 1.0, 1.0, 1.0],
                     [0.0, L, 0.0, -L],
                     [L, 0.0, -L, 0.0],
                     [nu, -nu, nu, -nu]])


def linear_matrices(p: QuadrotorParams = QuadrotorParams()):
    """(A (12, 12), B (12, 4)) of x' = A x + B u in the state order STATE_NAMES."""
    A = np.zeros((12, 12))
    A[IX, IVX] = A[IY, IVY] = A[IZ, IVZ] = 1.0
    A[IPHI, IP] = A[ITHETA, IQ] = A[IPSI, IR] = 1.0
    A[IVX, ITHETA] = p.g
    A[IVY, IPHI] = -p.g
    W = wrench_matrix(p)        # rows F, torque about y (pitch), torque about x (roll), yaw
    B = np.zeros((12, 4))
    B[IVZ] = W[0] / p.mass
    B[IQ] = W[1] / p.Iy
    B[IP] = W[2] / p.Ix
    B[IR] = W[3] / p.Iz
    return A, B


def quadrotor(**params) -> ControlAffineModel:
    """The linear quadrotor model as a ControlAffineModel (f = A x, g = B, box [-u_max, u_max]^4).

    Obstacles act on (x, y) only (position_indices (0, 1)): the warehouse obstacles are vertical
    cylinders. ``linear`` carries (A, B) for the exact integrator.
    """
    p = QuadrotorParams(**params)
    p.check()
    A, B = linear_matrices(p)
    Aj, Bj = jnp.asarray(A), jnp.asarray(B)

    def f(x, env):
        return Aj.astype(x.dtype) @ x

    def g(x, env):
        return Bj.astype(x.dtype)

    return ControlAffineModel(
        name="quadrotor",
        state_names=STATE_NAMES,
        input_names=INPUT_NAMES,
        f=f,
        g=g,
        u_min=(-p.u_max,) * 4,
        u_max=(p.u_max,) * 4,
        position_indices=(IX, IY),
        velocity_indices=(IVX, IVY, IVZ),
        linear=(A, B),
        translation_invariant=True,     # A has no position columns; the policies read p - path, p - c only
    )
