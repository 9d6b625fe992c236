"""Perception snapshot h_k (paper Sec. III-A) held in fixed-size, padded arrays.

The snapshot is a pytree of arrays whose shapes never change, so a new obstacle set
never recompiles the jitted filter step: obstacles beyond ``max_obstacles`` are
dropped (nearest kept), unused rows are masked out.
"""
from __future__ import annotations

from typing import NamedTuple

import jax.numpy as jnp  # noqa: F401  (Snapshot leaves may be jax arrays inside jit)
import numpy as np

OBSTACLE_FIELDS = ("x", "y", "z", "vx", "vy", "vz", "radius")


class Snapshot(NamedTuple):
    """Latest perceived world.

    Attributes:
      obstacles: (M, 7) rows [x, y, z, vx, vy, vz, radius]; positions at snapshot time, velocities
        used for constant-velocity prediction over the horizon.
      obstacle_mask: (M,) bool, True where a row is a real obstacle.
      friction: () friction estimate mu.
    """

    obstacles: jnp.ndarray
    obstacle_mask: jnp.ndarray
    friction: jnp.ndarray


def make_snapshot(obstacles=None, friction: float = 1.0, max_obstacles: int = 8,
                  reference_position=None) -> Snapshot:
    """Pad an (K, 7) obstacle array into a fixed-size Snapshot of NumPy arrays (before jit).

    If K > max_obstacles, the obstacles whose surfaces are nearest to ``reference_position``
    (the robot) are kept; without a reference the first ``max_obstacles`` rows are kept.
    """
    obs = np.zeros((0, 7)) if obstacles is None else np.asarray(obstacles, dtype=np.float64)
    if obs.size == 0:
        obs = np.zeros((0, 7))
    if obs.ndim != 2 or obs.shape[1] != 7:
        raise ValueError(f"obstacles must have shape (K, 7) [{' '.join(OBSTACLE_FIELDS)}], got {obs.shape}")
    if obs.shape[0] > max_obstacles:
        if reference_position is not None:
            ref = np.zeros(3)
            rp = np.asarray(reference_position, dtype=np.float64)
            ref[: rp.size] = rp
            d = np.linalg.norm(obs[:, : rp.size] - ref[: rp.size], axis=1) - obs[:, 6]
            obs = obs[np.argsort(d, kind="stable")[:max_obstacles]]
        else:
            obs = obs[:max_obstacles]
    padded = np.zeros((max_obstacles, 7))
    padded[:, 6] = 1.0
    padded[: obs.shape[0]] = obs
    mask = np.zeros(max_obstacles, dtype=bool)
    mask[: obs.shape[0]] = True
    return Snapshot(padded, mask, np.asarray(friction, dtype=np.float64))
