"""Double-integrator world (paper Sec. VI-A): a disk obstacle at the origin, a go-to-goal nominal.

Research-code geometry: obstacle radius 1.0 m plus robot radius 0.5 m. The nominal planner
knows nothing about the obstacle and drives straight through it; the filter must keep the
robot out while still letting it pass.
"""
from __future__ import annotations

import dataclasses

import numpy as np


@dataclasses.dataclass
class DoubleIntegratorWorld:
    """True dynamics p_dot = v, v_dot = u (exact ZOH integration), static or moving disks.

    Attributes:
      obstacles: (K, 7) rows [x, y, z, vx, vy, vz, radius] at t = 0 (constant velocity).
      robot_radius: m. sensing_range: obstacles whose surface is within this distance are
      reported (inf = all). a_max: actuator limit applied by the 'robot'.
    """

    x0: tuple = (-8.0, 0.0, 0.0, 0.0)
    goal: tuple = (8.0, 0.5)
    obstacles: np.ndarray = dataclasses.field(default_factory=lambda: np.array([[0.0, 0, 0, 0, 0, 0, 1.0]]))
    robot_radius: float = 0.5
    sensing_range: float = np.inf
    a_max: float = 0.5
    dt: float = 0.05

    def obstacles_at(self, t: float) -> np.ndarray:
        obs = np.array(self.obstacles, dtype=float).reshape(-1, 7).copy()
        obs[:, 0:3] += t * obs[:, 3:6]
        return obs

    def step(self, x, u):
        """Exact discretisation for constant u over dt (the actuator saturates at a_max)."""
        u = np.clip(np.asarray(u, float), -self.a_max, self.a_max)
        p, v = x[0:2], x[2:4]
        return np.concatenate([p + v * self.dt + 0.5 * u * self.dt ** 2, v + u * self.dt])

    def surface_distances(self, x, t: float) -> np.ndarray:
        obs = self.obstacles_at(t)
        return np.linalg.norm(obs[:, 0:2] - x[0:2], axis=1) - obs[:, 6] - self.robot_radius

    def clearance(self, x, t: float) -> float:
        d = self.surface_distances(x, t)
        return float(np.min(d)) if d.size else np.inf

    def visible_obstacles(self, x, t: float) -> np.ndarray:
        obs = self.obstacles_at(t)
        return obs[self.surface_distances(x, t) + self.robot_radius <= self.sensing_range]

    def friction(self, x) -> float:
        return 1.0

    state_names = ("px", "py", "vx", "vy")
    input_names = ("ax", "ay")

    def brake(self, x) -> np.ndarray:
        """What the robot does without a fresh command: decelerate to rest."""
        return -self.a_max * np.clip(np.asarray(x[2:4], float) / 0.1, -1.0, 1.0)

    goal_tolerance = 0.5         # m: the goal counts as reached closer than this

    def goal_reached(self, x, tol: float | None = None) -> bool:
        tol = self.goal_tolerance if tol is None else tol
        return bool(np.linalg.norm(np.asarray(x[0:2]) - self.goal) < tol)


@dataclasses.dataclass
class GoToGoalPlanner:
    """Nominal: track the velocity v_des = v_max * dir(goal - p) * min(1, dist / slow_radius).

    u = k_v (v_des - v), saturated to the input box. Knows nothing about obstacles.
    """

    goal: tuple = (8.0, 0.5)
    v_max: float = 1.5
    k_v: float = 1.0
    slow_radius: float = 2.0
    a_max: float = 0.5

    def command(self, x, t: float = 0.0, mu: float = 1.0) -> np.ndarray:
        d = np.asarray(self.goal, float) - np.asarray(x[0:2], float)
        dist = float(np.linalg.norm(d))
        v_des = np.zeros(2) if dist < 1e-9 else self.v_max * d / dist * min(1.0, dist / self.slow_radius)
        return np.clip(self.k_v * (v_des - np.asarray(x[2:4], float)), -self.a_max, self.a_max)
