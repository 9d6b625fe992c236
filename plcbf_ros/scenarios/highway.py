"""Highway with black ice (paper Sec. VI-B): straight 3-lane road, ice patch, static obstacles.

Geometry and sampling follow ../shared/reference/parameters.md: lanes 4 m wide centred at
y = -4, 0, 4 (road edges at +-6 m); a black-ice circle (mu = 0.25) centred at x = 70 m, radius
15 m, mu = 1.0 elsewhere; one or two radius-2 m obstacles in distinct lanes inside the patch
(sampled as in the research code's benchmark, see sample_layout); vehicle radius 1.5 m; start x = 5 m,
V = 10 m/s; 14 s episodes at dt = 0.05 s.

Road edges: the body leaves the road when its side (half width 0.95 m) crosses an edge, i.e.
|py| > 5.05 m; the filter keeps |py| <= 5.0 m (half-planes in config/highway.yaml).

Sensing: obstacles are reported only when their surface is within ``sensing_range`` of the vehicle
centre (default 30 m). Rear-wheel braking on ice is friction limited to mu Fz_r / m = 1.23 m/s^2,
so stopping from 10 m/s takes 10^2 / (2 * 1.23) = 41 m, plus the 3.5 m clearance: an obstacle first
seen on the ice (<= 30 m away) cannot be avoided by braking alone, while on dry asphalt
(3.59 m/s^2: 13.9 m + 3.5 m) it can.

Friction estimate: the friction under the vehicle now ("updated only after the vehicle enters the
segment"); filter and planner use it for their whole horizon.
"""
from __future__ import annotations

import dataclasses
import functools
import math

import jax
import jax.numpy as jnp
import numpy as np

from ..models import Env
from ..models.vehicle import STATE_NAMES, INPUT_NAMES, VehicleParams, vehicle

LANES = (-4.0, 0.0, 4.0)
LANE_WIDTH = 4.0
ROAD_HALF_WIDTH = 6.0
VEHICLE_HALF_WIDTH = 0.95      # off the road = the body's side beyond the road edge
BETA_MAX = math.radians(45.0)
R_MAX = 2.0


def sample_layout(rng: np.random.Generator) -> np.ndarray:
    """One or two radius-2 m obstacles (K, 7) in distinct lanes inside the ice patch.

    The distribution of the research code's benchmark (tkkim-robot/plcbf, black-ice benchmark):
    one or two obstacles with probability 1/2 each; the first at x ~ U(79, 83); alone, it is in
    the centre/left/right lane with probability 0.7/0.15/0.15; with a second one, the first is in
    the centre lane and the second in the left (0.7) or right (0.3) lane at
    x = clip(x1 + U(-3.5, 2.0), 75, 85), moved to x1 + 1 m when closer than 0.8 m to x1.
    """
    two = rng.integers(1, 3) == 2
    x1 = rng.uniform(79.0, 83.0)
    if not two:
        lane = rng.choice(3, p=[0.15, 0.7, 0.15])        # right, centre, left
        return np.array([[x1, LANES[lane], 0, 0, 0, 0, 2.0]], dtype=float)
    lane2 = 2 if rng.uniform() < 0.7 else 0
    x2 = float(np.clip(x1 + rng.uniform(-3.5, 2.0), 75.0, 85.0))
    if abs(x2 - x1) < 0.8:
        x2 = float(np.clip(x1 + 1.0, 75.0, 85.0))
    return np.array([[x1, LANES[1], 0, 0, 0, 0, 2.0], [x2, LANES[lane2], 0, 0, 0, 0, 2.0]], dtype=float)


@dataclasses.dataclass
class HighwayWorld:
    """True vehicle dynamics (RK4, the friction under the car) and the road around it."""

    obstacles: np.ndarray = dataclasses.field(default_factory=lambda: np.array([[81.0, 0, 0, 0, 0, 0, 2.0]]))
    v0: float = 10.0
    x_start: float = 5.0
    ice_center: tuple = (70.0, 0.0)
    ice_radius: float = 15.0
    mu_ice: float = 0.25
    mu_dry: float = 1.0
    sensing_range: float = 30.0
    robot_radius: float = 1.5
    dt: float = 0.05
    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __post_init__(self):
        self.obstacles = np.asarray(self.obstacles, float).reshape(-1, 7)
        self.model = vehicle()
        self.x0 = np.array([self.x_start, 0.0, 0.0, 0.0, 0.0, self.v0, 0.0, 0.0])
        self._step = _rk4_step(float(self.dt))

    # -- environment -----------------------------------------------------------------------
    def true_friction(self, x) -> float:
        d = math.hypot(x[0] - self.ice_center[0], x[1] - self.ice_center[1])
        return self.mu_ice if d <= self.ice_radius else self.mu_dry

    def friction(self, x) -> float:
        """Friction estimate published to planner and filter: the surface under the vehicle."""
        return self.true_friction(x)

    def obstacles_at(self, t: float) -> np.ndarray:
        return self.obstacles.copy()

    def surface_distances(self, x, t: float = 0.0) -> np.ndarray:
        return np.hypot(self.obstacles[:, 0] - x[0], self.obstacles[:, 1] - x[1]) - self.obstacles[:, 6]

    def visible_obstacles(self, x, t: float = 0.0) -> np.ndarray:
        return self.obstacles[self.surface_distances(x, t) <= self.sensing_range]

    def clearance(self, x, t: float = 0.0) -> float:
        d = self.surface_distances(x, t) - self.robot_radius
        return float(np.min(d)) if d.size else math.inf

    def failure(self, x, t: float = 0.0):
        """'collision', 'off_road', 'loss_of_control' or None."""
        if self.clearance(x, t) < 0:
            return "collision"
        if abs(x[1]) > ROAD_HALF_WIDTH - VEHICLE_HALF_WIDTH:
            return "off_road"
        if abs(x[4]) > BETA_MAX or abs(x[3]) > R_MAX:
            return "loss_of_control"
        return None

    def goal_reached(self, x) -> bool:
        return False

    # -- dynamics --------------------------------------------------------------------------
    def step(self, x, u):
        p = VehicleParams()
        u = np.clip(np.asarray(u, float), [-p.delta_rate_max, -p.tau_rate_max], [p.delta_rate_max, p.tau_rate_max])
        return np.asarray(self._step(np.asarray(x, float), u, self.true_friction(x)))

    def brake(self, x) -> np.ndarray:
        """Without a fresh command: straighten the wheel and brake."""
        return np.array([-8.0 * x[6], 20.0 * (-4000.0 - x[7])])


@functools.lru_cache(maxsize=None)
def _rk4_step(dt: float):
    """The true dynamics of the default vehicle (every world's model): RK4 over dt with the command held
    (the rollouts' integrator, constant u). One jitted step per dt in a process: every world (one per
    trial) then reuses its trace and compilation (~0.7 s of CPU each, below the persistent cache's
    threshold)."""
    from ..core.rollout import integrate_step

    model = vehicle()

    @jax.jit
    def step(x, u, mu):
        return integrate_step(model, lambda z, k: u, x, 0, Env(mu=jnp.asarray(mu)), dt, "rk4")

    return step


class LaneKeepPlanner:
    """A simple obstacle-unaware nominal: hold the nearest lane centre, track v_ref (no plan).

    Used where the MPCC is not wanted (tests, a baseline); the scenario's nominal is the MPCC.
    """

    def __init__(self, v_ref: float = 10.0):
        self.v_ref = v_ref
        self.plan = None

    def command(self, x, t: float = 0.0, mu: float = 1.0) -> np.ndarray:
        lane = LANE_WIDTH * round(float(x[1]) / LANE_WIDTH)
        delta_des = np.clip(-0.15 * (x[1] - lane) - 0.6 * x[2] - 0.1 * x[3], -0.3, 0.3)
        tau_des = 0.5 * (self.v_ref - x[5]) * 2500.0 * 0.35
        return np.array([8.0 * (delta_des - x[6]), 20.0 * (np.clip(tau_des, -4000, 4000) - x[7])])
