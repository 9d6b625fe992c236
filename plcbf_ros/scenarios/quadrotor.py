"""Warehouse quadrotor world (paper Sec. VI-C, Table II, Fig. 3): static pillars, bouncing dynamic
obstacles, limited sensing, the waypoint nominal planner. ROS-free.

Geometry and sampling follow ../shared/reference/quadrotor.md (the research code's benchmark):
  * arena 100 m x 100 m; 16 known static obstacles (vertical cylinders, radius 7 m) at
    {20, 40, 60, 80}^2; every distance is in x-y;
  * 45 dynamic obstacles of radius 2.4 m per trial (``sample_dynamic_obstacles``); each moves at
    constant velocity and bounces off the walls x, y in {2, 98} (velocity component flipped after a
    step that ends outside, the position is not clamped);
  * start (10, 10) at z = 0, at rest; nine zig-zag waypoints to the goal (90, 90) (goal radius 5 m);
  * robot radius 1.0 m: collision means ||p_xy - c|| < r_obs + 1.0 with the true obstacle positions;
  * episodes of 350 steps (17.5 s) at dt = 0.05 s.

Sensing is enforced (the research code only colours its plot with it): a dynamic obstacle reaches
the filter only while its surface is within ``sensing_range`` = 13 m of the robot centre
(||p_xy - c|| - r_obs <= 13); the static ones are always known. The filter receives positions and
velocities at the current time and predicts at constant velocity.

Time stepping: at step k the filter sees the obstacles at time k dt and the robot at time k dt; the
robot then moves to (k+1) dt and is checked against the obstacles at (k+1) dt. (The research code
hands the filter the obstacles already stepped to (k+1) dt: one step of look-ahead that a real
robot does not have.)
"""
from __future__ import annotations

import dataclasses

import numpy as np

from ..models.base import zoh_matrices
from ..models.quadrotor import INPUT_NAMES, STATE_NAMES, QuadrotorParams, linear_matrices

ARENA = 100.0
BOUNCE_LO, BOUNCE_HI = 2.0, 98.0
STATIC_RADIUS = 7.0
STATIC_CENTRES = tuple((float(x), float(y)) for x in (20, 40, 60, 80) for y in (20, 40, 60, 80))
WAYPOINTS = ((10.0, 10.0), (30.0, 10.0), (30.0, 30.0), (50.0, 30.0), (50.0, 50.0), (70.0, 50.0), (70.0, 70.0),
             (90.0, 70.0), (90.0, 90.0))
START = (10.0, 10.0)
GOAL = (90.0, 90.0)
GOAL_RADIUS = 5.0
ROBOT_RADIUS = 1.0
SAFETY_MARGIN = 1.3
SENSING_RANGE = 13.0
EPISODE_STEPS = 350


@dataclasses.dataclass(frozen=True)
class ObstacleSampling:
    """The research code's Table II sampling (BR defaults)."""

    count: int = 45
    radius: float = 2.4
    speed_min: float = 3.0
    speed_max: float = 4.5
    start_exclusion: float = 18.0        # reject x <= 18 and y <= 18
    start_clearance: float = 8.0         # reject within 8 m of the start
    static_clearance: float = 0.2        # reject within 7 + r + 0.2 of a static centre
    mutual_clearance: float = 0.2        # reject within 2 r + 0.2 of a placed obstacle
    attempts: int = 2000


def sample_velocity(rng: np.random.Generator, s: ObstacleSampling = ObstacleSampling()) -> np.ndarray:
    """speed ~ U(3, 4.5); 45 %: along +-x with a small y drift U(-0.25, 0.25); 45 %: along +-y; 10 %: any heading."""
    speed = rng.uniform(s.speed_min, s.speed_max)
    mode = rng.uniform()
    if mode < 0.45:
        return np.array([speed if rng.uniform() < 0.5 else -speed, rng.uniform(-0.25, 0.25)])
    if mode < 0.90:
        return np.array([rng.uniform(-0.25, 0.25), speed if rng.uniform() < 0.5 else -speed])
    heading = rng.uniform(0.0, 2.0 * np.pi)
    return speed * np.array([np.cos(heading), np.sin(heading)])


def sample_dynamic_obstacles(rng: np.random.Generator, s: ObstacleSampling = ObstacleSampling()) -> np.ndarray:
    """(N, 7) rows [x, y, 0, vx, vy, 0, r]: positions by rejection sampling, then velocities.

    Positions x, y ~ U(3, 97), rejected in the start corner, near the start, near a static pillar or
    near an obstacle already placed (an obstacle that finds no place in ``attempts`` draws is left out,
    as in the research code). The per-obstacle draw order is position attempts, then velocity.
    """
    statics = np.asarray(STATIC_CENTRES)
    rows = []
    for _ in range(s.count):
        for _attempt in range(s.attempts):
            x, y = rng.uniform(3.0, 97.0), rng.uniform(3.0, 97.0)
            if x <= s.start_exclusion and y <= s.start_exclusion:
                continue
            if np.hypot(x - START[0], y - START[1]) < s.start_clearance:
                continue
            if np.any(np.hypot(statics[:, 0] - x, statics[:, 1] - y) < STATIC_RADIUS + s.radius + s.static_clearance):
                continue
            if rows and np.any(np.hypot(np.array([r[0] for r in rows]) - x, np.array([r[1] for r in rows]) - y)
                               < 2 * s.radius + s.mutual_clearance):
                continue
            v = sample_velocity(rng, s)
            rows.append([x, y, 0.0, v[0], v[1], 0.0, s.radius])
            break
    return np.asarray(rows, float).reshape(-1, 7)


def static_obstacles() -> np.ndarray:
    """(16, 7) rows of the known pillars (zero velocity)."""
    return np.array([[cx, cy, 0.0, 0.0, 0.0, 0.0, STATIC_RADIUS] for cx, cy in STATIC_CENTRES])


def propagate(dynamic: np.ndarray, steps: int, dt: float) -> np.ndarray:
    """(steps + 1, N, 7) obstacle rows at k dt: x += v dt, then a component of v flips where the new
    position is outside [2, 98] (research-code wall bounce)."""
    out = np.empty((steps + 1,) + dynamic.shape)
    cur = dynamic.copy()
    out[0] = cur
    for k in range(1, steps + 1):
        cur = cur.copy()
        cur[:, 0:2] += cur[:, 3:5] * dt
        for j in (0, 1):
            flip = (cur[:, j] < BOUNCE_LO) | (cur[:, j] > BOUNCE_HI)
            cur[flip, 3 + j] *= -1.0
        out[k] = cur
    return out


@dataclasses.dataclass
class WarehouseWorld:
    """True dynamics (exact ZOH of the linear model, motor forces saturated), obstacles, sensing."""

    dynamic: np.ndarray = dataclasses.field(default_factory=lambda: np.zeros((0, 7)))
    sensing_range: float = SENSING_RANGE
    robot_radius: float = ROBOT_RADIUS
    dt: float = 0.05
    max_steps: int = EPISODE_STEPS
    state_names = STATE_NAMES
    input_names = INPUT_NAMES

    def __post_init__(self):
        self.dynamic = np.asarray(self.dynamic, float).reshape(-1, 7)
        self.static = static_obstacles()
        self.params = QuadrotorParams()
        A, B = linear_matrices(self.params)
        self.Ad, self.Bd = zoh_matrices(A, B, self.dt)
        self.x0 = np.zeros(12)
        self.x0[0:2] = START
        self.goal = GOAL
        self.waypoints = np.asarray(WAYPOINTS)
        self._traj = propagate(self.dynamic, self.max_steps, self.dt)

    @classmethod
    def sampled(cls, rng: np.random.Generator, **kw) -> "WarehouseWorld":
        return cls(dynamic=sample_dynamic_obstacles(rng), **kw)

    # -- obstacles -------------------------------------------------------------------------
    def _k(self, t: float) -> int:
        k = max(int(round(t / self.dt)), 0)
        if k >= len(self._traj):       # ROS runs may outlast the precomputed horizon
            more = propagate(self._traj[-1], max(k - len(self._traj) + 1, self.max_steps), self.dt)
            self._traj = np.concatenate([self._traj, more[1:]])
        return k

    def dynamic_at(self, t: float) -> np.ndarray:
        k = self._k(t)                 # first: _k may extend self._traj
        return self._traj[k].copy()

    def obstacles_at(self, t: float) -> np.ndarray:
        """All obstacles (static first) at time t, true positions."""
        return np.concatenate([self.static, self.dynamic_at(t)])

    def sensed_mask(self, x, t: float) -> np.ndarray:
        """(N,) True for the dynamic obstacles inside the sensing range at time t."""
        dyn = self.dynamic_at(t)
        return np.hypot(dyn[:, 0] - x[0], dyn[:, 1] - x[1]) - dyn[:, 6] <= self.sensing_range

    @property
    def n_map_obstacles(self) -> int:
        """Leading rows of visible_obstacles from the known map (the pillars): exact under a perception model."""
        return len(self.static)

    def visible_obstacles(self, x, t: float = 0.0) -> np.ndarray:
        """What perception reports: the static pillars and the sensed dynamic obstacles."""
        dyn = self.dynamic_at(t)
        return np.concatenate([self.static, dyn[self.sensed_mask(x, t)]])

    def clearance(self, x, t: float = 0.0) -> float:
        """True clearance of the airframe (radius 1.0 m) to the nearest obstacle surface."""
        obs = self.obstacles_at(t)
        d = np.hypot(obs[:, 0] - x[0], obs[:, 1] - x[1]) - obs[:, 6] - self.robot_radius
        return float(np.min(d))

    def failure(self, x, t: float = 0.0):
        return "collision" if self.clearance(x, t) < 0 else None

    def friction(self, x) -> float:
        return 1.0

    goal_tolerance = GOAL_RADIUS     # m (horizontal)

    def goal_reached(self, x) -> bool:
        return bool(np.hypot(x[0] - self.goal[0], x[1] - self.goal[1]) < GOAL_RADIUS)

    # -- dynamics --------------------------------------------------------------------------
    def step(self, x, u):
        u = np.clip(np.asarray(u, float), -self.params.u_max, self.params.u_max)
        return self.Ad @ np.asarray(x, float) + self.Bd @ u

    def brake(self, x) -> np.ndarray:
        """Without a fresh command: brake to hover (the stop policy's law)."""
        return np.clip(accel_to_input_np(x, -3.0 * np.asarray(x[3:5], float)), -self.params.u_max, self.params.u_max)


# ------------------------------------------------------------------------------------------
# The nominal planner (NumPy, independent of the JAX policies)
# ------------------------------------------------------------------------------------------
GAINS = {"a_max": 8.0, "k_ang": 10.0, "kd_ang": 4.0, "kp_z": 4.0, "kd_z": 3.0, "z_ref": 0.0}


def accel_to_input_np(x, a_xy, gains=GAINS, p: QuadrotorParams = QuadrotorParams()) -> np.ndarray:
    """NumPy attitude loop: motor forces that track a_xy at constant altitude and yaw (not clipped)."""
    from ..models.quadrotor import wrench_matrix

    a = np.asarray(a_xy, float)
    n = float(np.hypot(*a))
    if n > gains["a_max"]:
        a = a * gains["a_max"] / n
    az = gains["kp_z"] * (gains["z_ref"] - x[2]) - gains["kd_z"] * x[5]
    theta_des, phi_des = a[0] / p.g, -a[1] / p.g
    w = np.array([p.mass * az,
                  p.Iy * (gains["k_ang"] * (theta_des - x[7]) - gains["kd_ang"] * x[10]),
                  p.Ix * (gains["k_ang"] * (phi_des - x[6]) - gains["kd_ang"] * x[9]),
                  p.Iz * (gains["k_ang"] * (0.0 - x[8]) - gains["kd_ang"] * x[11])])
    return np.linalg.solve(wrench_matrix(p), w)


class WaypointPlanner:
    """The obstacle-unaware nominal: visit the waypoints in order (research code's controller).

    wp_idx starts at 1. Per command: if the target is within ``switch_radius`` (1 m), advance; then, if
    the target has been passed along its segment (d < 0), advance once more. The law tracks the
    segment W[wp_idx - 1] -> W[wp_idx] (policies.quadrotor.waypoint_velocity). ``path`` =
    W[0 .. wp_idx] after each call (what the filter's waypoint and retrace policies read).
    """

    def __init__(self, waypoints=WAYPOINTS, v_max=3.5, kp_v=7.0, k_lat=1.2, v_lat_max=2.5, switch_radius=1.0,
                 u_max=10.0):
        self.W = np.asarray(waypoints, float)
        self.v_max, self.kp_v, self.k_lat, self.v_lat_max = v_max, kp_v, k_lat, v_lat_max
        self.switch_radius = switch_radius
        self.u_max = u_max
        self.wp_idx = 1
        self.plan = None
        self.path = self.W[: self.wp_idx + 1].copy()

    def _segment(self):
        target, prev = self.W[self.wp_idx], self.W[max(self.wp_idx - 1, 0)]
        seg = target - prev
        s = seg / np.linalg.norm(seg) if np.linalg.norm(seg) > 1e-9 else np.zeros(2)
        return target, prev, s

    def update_index(self, p) -> None:
        last = len(self.W) - 1
        if np.linalg.norm(self.W[self.wp_idx] - p) < self.switch_radius and self.wp_idx < last:
            self.wp_idx += 1
        target, _, s = self._segment()
        if np.dot(target - p, s) < 0 and self.wp_idx < last:
            self.wp_idx += 1
        self.path = self.W[: self.wp_idx + 1].copy()

    def velocity(self, p) -> np.ndarray:
        target, prev, s = self._segment()
        n = np.array([-s[1], s[0]])
        d = float(np.dot(target - p, s))
        v_long = (1.0 if d >= 0 else -1.0) * min(self.v_max, np.sqrt(2.0 * GAINS["a_max"] * abs(d)))
        v_lat = float(np.clip(-self.k_lat * np.dot(p - prev, n), -self.v_lat_max, self.v_lat_max))
        v = v_long * s + v_lat * n
        sp = float(np.linalg.norm(v))
        return v * self.v_max / sp if sp > self.v_max else v

    def command(self, x, t: float = 0.0, mu: float = 1.0) -> np.ndarray:
        x = np.asarray(x, float)
        p = x[0:2]
        self.update_index(p)
        a = self.kp_v * (self.velocity(p) - x[3:5])
        return np.clip(accel_to_input_np(x, a), -self.u_max, self.u_max)
