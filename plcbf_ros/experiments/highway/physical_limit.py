"""The physical speed limit of a highway layout: the highest v_ref at which some escape exists.

Definition (docs/highway_speed.md). For a layout and a target speed v_ref:

  1. Cruise. The car starts as in a trial (x = 5 m, centre lane, V = v_ref) and lane-keeps at v_ref
     (scenarios.highway.LaneKeepPlanner, the world's true dynamics, no filter) until the first hazard
     reaches it: the first step k_ref at which an obstacle's surface is within the sensing range (30 m)
     or the friction under the car differs from the start's. Before k_ref nothing the car senses tells
     it to leave its lane or slow down. (For the benchmark's layouts, obstacles at x >= 75 m and the
     ice from x = 55 m on the centre line, the first obstacle is always sensed before the ice.)
  2. Brute force. From the state at k_ref every maneuver of ``limit_family`` is integrated with the
     true model (RK4, dt = 0.05 s, the friction under each state: ice where the patch is) against every
     obstacle of the layout (also those not yet sensed: perfect knowledge from k_ref on).
  3. Escape. A maneuver escapes when none of the states it reaches over the horizon (8 s by default)
     fails the world's test (a collision with an obstacle at its true radius and the vehicle's 1.5 m,
     off the road, |beta| > 45 deg or |r| > 2 rad/s) and at the horizon's end it has stopped
     (V <= 0.5 m/s) or passed every obstacle (px >= max(x_obs + r_obs) + 1.5 m).

The limit of a layout is the highest speed v of the grid (default 10, 10.5, ..., 20 m/s; V_max of the
model is 20 m/s) such that every grid speed up to v has an escape; ``highest_escape`` is the highest grid
speed with one at all (they differ where escaping is not monotone in speed, which the report lists).

It is an upper bound for any filter with this sensing range (a causal filter knows less than the
brute force from k_ref on, and cannot usefully act before) up to the family's coverage: a speed with
no escape in the family may still have one outside it. The family (``limit_family``) is the union of
  * the audit's two-stage open-loop family (highway/audit.py, 840 maneuvers: steering and torque
    targets held for t1, then others), and
  * a two-stage closed-loop family built from the library's own controller (policies/vehicle.py,
    ``_lateral_steer``, with the TRUE friction): drive py to y1 with lateral acceleration limit
    a1 mu g and wheel-torque target tau1 for t1, then to y2 with tau2. Partial lane changes
    (y1 = +-2, +-3.5), full ones (+-4), to the road's edge (+-4.5), brake-and-swerve (tau1 < 0),
    braking in lane (y1 = 0), at several lateral rates (a1).
Every maneuver, its rows and its description, is in ``limit_family``; everything runs as one jitted
lax.scan over the horizon, vmapped over maneuvers and layouts.
"""
from __future__ import annotations

import dataclasses
import math

import numpy as np

GRID = tuple(10.0 + 0.5 * k for k in range(21))       # 10 .. 20 m/s
HORIZON_S = 8.0
V_STOP = 0.5
FAR = 1.0e6                                          # padding obstacles (no real one is this far)

# rows: kind (0 open-loop steering, 1 lateral target), s1, a1, tau1, switch step j1, s2, a2, tau2
# (s: the steering target [rad] for kind 0, the lateral target py [m] for kind 1; a: a_frac, kind 1 only)
COLS = ("kind", "s1", "a1", "tau1", "j1", "s2", "a2", "tau2")


@dataclasses.dataclass(frozen=True)
class LimitFamily:
    rows: np.ndarray              # (M, 8), COLS

    @property
    def size(self) -> int:
        return len(self.rows)

    def describe(self, i: int) -> str:
        kind, s1, a1, t1, j1, s2, a2, t2 = self.rows[i]
        sec = j1 * 0.05
        if kind == 0:
            return (f"steer {math.degrees(s1):g} deg, tau {t1:g} N m for {sec:g} s, then steer "
                    f"{math.degrees(s2):g} deg, tau {t2:g} N m")
        return f"to y {s1:g} m (a {a1:g} mu g), tau {t1:g} N m for {sec:g} s, then to y {s2:g} m, tau {t2:g} N m"


def open_loop_rows(dt: float, deltas1=(-20, -10, -5, 0, 5, 10, 20), taus1=(-4000.0, -2000.0, 0.0, 1000.0),
                   switch_s=(0.5, 1.0, 1.5), deltas2=(-10, -5, 0, 5, 10), taus2=(-4000.0, 0.0)) -> np.ndarray:
    """The audit's two-stage family (highway/audit.py two_stage_family), as rows."""
    return np.array([(0.0, math.radians(d1), 0.0, t1, round(s / dt), math.radians(d2), 0.0, t2)
                     for d1 in deltas1 for t1 in taus1 for s in switch_s for d2 in deltas2 for t2 in taus2], float)


def target_rows(dt: float, ys1=(-4.5, -4.0, -3.5, -2.0, 0.0, 2.0, 3.5, 4.0, 4.5), a_fracs=(0.6, 1.2, 2.0),
                taus1=(-4000.0, -2000.0, 0.0), switch_s=(0.5, 1.0, 1.5, 2.0, 3.0), ys2=(-4.0, 0.0, 4.0),
                a2: float = 1.2, taus2=(-4000.0, 0.0)) -> np.ndarray:
    """The closed-loop two-stage family (module docstring), as rows."""
    return np.array([(1.0, y1, a, t1, round(s / dt), y2, a2, t2)
                     for y1 in ys1 for a in a_fracs for t1 in taus1 for s in switch_s for y2 in ys2 for t2 in taus2],
                    float)


def limit_family(dt: float = 0.05) -> LimitFamily:
    return LimitFamily(np.concatenate([open_loop_rows(dt), target_rows(dt)]))


def _escape_fn(dt: float, steps: int, robot_radius: float, ice_center, ice_radius: float, mu_ice: float,
               mu_dry: float):
    """jit((X0 (L, 8), obstacles (L, K, 7), x_clear (L,), rows (M, 8)) -> ok (L, M))."""
    import jax
    import jax.numpy as jnp

    from ...models.vehicle import VehicleParams
    from ...policies.vehicle import DELTA_MAX, LATERAL_DEFAULTS, _lateral_steer
    from ...scenarios.highway import BETA_MAX, R_MAX, ROAD_HALF_WIDTH, VEHICLE_HALF_WIDTH, _rk4_step

    p = VehicleParams()
    rate = jnp.array([p.delta_rate_max, p.tau_rate_max])
    step = _rk4_step(float(dt))
    lat = {k: LATERAL_DEFAULTS[k] for k in ("kp", "kd", "k_r", "k_psi")}

    def mu_at(x):
        d = jnp.hypot(x[0] - ice_center[0], x[1] - ice_center[1])
        return jnp.where(d <= ice_radius, mu_ice, mu_dry)

    def control(x, row, j, mu):
        kind, s1, a1, t1, j1, s2, a2, t2 = (row[i] for i in range(8))
        first = j < j1
        s, a, tau = jnp.where(first, s1, s2), jnp.where(first, a1, a2), jnp.where(first, t1, t2)
        lateral = jnp.clip(_lateral_steer(x, s, {**lat, "a_frac": a}, mu), -DELTA_MAX, DELTA_MAX)
        delta_des = jnp.where(kind < 0.5, s, lateral)
        k_delta = jnp.where(kind < 0.5, 8.0, LATERAL_DEFAULTS["k_delta"])
        u = jnp.stack([k_delta * (delta_des - x[6]), 20.0 * (tau - x[7])])
        return jnp.clip(u, -rate, rate)

    def fails(x, obstacles):
        d = jnp.hypot(x[0] - obstacles[:, 0], x[1] - obstacles[:, 1]) - obstacles[:, 6]
        return (jnp.any(d < robot_radius) | (jnp.abs(x[1]) > ROAD_HALF_WIDTH - VEHICLE_HALF_WIDTH)
                | (jnp.abs(x[4]) > BETA_MAX) | (jnp.abs(x[3]) > R_MAX))

    def one(x0, obstacles, x_clear, row):
        def body(carry, j):
            x, ok = carry
            mu = mu_at(x)
            x = step(x, control(x, row, j, mu), mu)
            return (x, ok & ~fails(x, obstacles)), None

        (x, ok), _ = jax.lax.scan(body, (x0, jnp.asarray(True)), jnp.arange(steps))
        return ok & ((x[5] <= V_STOP) | (x[0] >= x_clear))

    per_rows = jax.vmap(one, in_axes=(None, None, None, 0))
    return jax.jit(jax.vmap(per_rows, in_axes=(0, 0, 0, None)))


def cruise(v_ref: float, steps: int = 280, world_kw=None) -> np.ndarray:
    """(steps + 1, 8): the lane-keeping cruise at v_ref from the trial's start, no obstacles, true dynamics."""
    from ...scenarios.highway import HighwayWorld, LaneKeepPlanner

    world = HighwayWorld(obstacles=np.zeros((0, 7)), v0=v_ref, **(world_kw or {}))
    planner = LaneKeepPlanner(v_ref)
    xs = [world.x0]
    for k in range(steps):
        x = xs[-1]
        xs.append(world.step(x, planner.command(x, k * world.dt, world.true_friction(x))))
    return np.array(xs)


def reference_step(traj: np.ndarray, obstacles: np.ndarray, world) -> int:
    """k_ref: the first step of the cruise at which an obstacle is within the sensing range or the friction
    under the car differs from the start's (the module docstring's step 1); the last step if neither."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 7)
    mu0 = world.true_friction(traj[0])
    for k, x in enumerate(traj):
        d = np.hypot(obstacles[:, 0] - x[0], obstacles[:, 1] - x[1]) - obstacles[:, 6]
        if (d.size and np.min(d) <= world.sensing_range) or world.true_friction(x) != mu0:
            return k
    return len(traj) - 1


class EscapeSearch:
    """The brute force for (layout, speed) pairs, jitted once: ``counts(pairs)`` -> per pair the number of
    escaping maneuvers, the first one's index (-1: none) and px at k_ref."""

    def __init__(self, layouts, horizon_s: float = HORIZON_S, family: LimitFamily | None = None, world_kw=None,
                 chunk: int = 10):
        from ...precision import enable_x64
        from ...scenarios.highway import HighwayWorld

        enable_x64()
        self.world_kw = world_kw
        self.world = world = HighwayWorld(obstacles=np.zeros((0, 7)), **(world_kw or {}))
        self.family = family or limit_family(world.dt)
        self.steps = int(round(horizon_s / world.dt))
        self.fn = _escape_fn(world.dt, self.steps, world.robot_radius, tuple(world.ice_center), world.ice_radius,
                             world.mu_ice, world.mu_dry)
        self.layouts = [np.asarray(o, float).reshape(-1, 7) for o in layouts]
        K = max(len(o) for o in self.layouts)
        self.obst = np.zeros((len(layouts), K, 7))
        self.obst[:, :, 0] = FAR
        for j, o in enumerate(self.layouts):
            self.obst[j, :len(o)] = o
        self.x_clear = np.array([np.max(o[:, 0] + o[:, 6]) + world.robot_radius for o in self.layouts])
        self.chunk = int(chunk)
        self._cruise = {}

    def start_state(self, j: int, v: float) -> np.ndarray:
        if v not in self._cruise:
            self._cruise[v] = cruise(v, world_kw=self.world_kw)
        traj = self._cruise[v]
        return traj[reference_step(traj, self.layouts[j], self.world)]

    def counts(self, pairs) -> tuple:
        """pairs: [(layout index, v_ref)] -> (escapes (n,), first (n,), ref_x (n,))."""
        pairs = list(pairs)
        n = len(pairs)
        escapes, first, ref_x = np.zeros(n, int), np.full(n, -1), np.zeros(n)
        rows = np.asarray(self.family.rows, float)
        for lo in range(0, n, self.chunk):
            sel = [pairs[(lo + c) % n] for c in range(self.chunk)]       # fixed chunk shape: one compilation
            X0 = np.array([self.start_state(j, v) for j, v in sel])
            idx = np.array([j for j, _ in sel])
            ok = np.asarray(self.fn(X0, self.obst[idx], self.x_clear[idx], rows))
            for c in range(min(self.chunk, n - lo)):
                escapes[lo + c] = int(ok[c].sum())
                first[lo + c] = int(np.argmax(ok[c])) if ok[c].any() else -1
                ref_x[lo + c] = X0[c, 0]
        return escapes, first, ref_x


@dataclasses.dataclass
class LimitResult:
    """Per layout: ``limit`` (module docstring; None: no escape at the grid's first speed) and, per evaluated
    speed, the escaping maneuvers' count, the first one's description and px at k_ref (``evaluated``)."""

    grid: tuple
    search: str                  # 'grid' (every speed evaluated) or 'bisect' (assumes monotone escaping)
    limit: list
    highest_escape: list         # 'grid' only: the highest grid speed with an escape (else None)
    evaluated: list              # per layout {v_ref: (escapes, first description or None, ref px)}
    family_size: int

    def non_monotone(self) -> list:
        return [j for j, (a, b) in enumerate(zip(self.limit, self.highest_escape))
                if self.search == "grid" and a != b]


def physical_limit(layouts, grid=GRID, search: str = "bisect", progress=None, **kw) -> LimitResult:
    """The limit of every layout (list of (K, 7) obstacle arrays) on ``grid``: search 'grid' evaluates every
    speed (and so checks monotonicity), 'bisect' bisects every layout at once (each round one batch)."""
    es = EscapeSearch(layouts, **kw)
    L, grid = len(layouts), tuple(float(v) for v in grid)
    evaluated = [dict() for _ in range(L)]

    def run(pairs):
        e, f, x = es.counts(pairs)
        for (j, v), ei, fi, xi in zip(pairs, e, f, x):
            evaluated[j][v] = (int(ei), es.family.describe(int(fi)) if fi >= 0 else None, float(xi))
        if progress is not None:
            progress(f"  {len(pairs)} (layout, v_ref) pairs: {int(np.sum(e > 0))} with an escape")

    def has(j, i):
        return evaluated[j][grid[i]][0] > 0

    if search == "grid":
        run([(j, v) for v in grid for j in range(L)])
        limit, highest = [], []
        for j in range(L):
            best = None
            for i, v in enumerate(grid):
                if not has(j, i):
                    break
                best = v
            limit.append(best)
            highest.append(max((v for i, v in enumerate(grid) if has(j, i)), default=None))
        return LimitResult(grid, search, limit, highest, evaluated, es.family.size)
    if search != "bisect":
        raise ValueError(f"search: 'grid' or 'bisect', not {search!r}")
    run([(j, grid[0]) for j in range(L)] + [(j, grid[-1]) for j in range(L)])
    lo = [0 if has(j, 0) else None for j in range(L)]           # grid[lo] has an escape
    hi = [len(grid) - 1 for _ in range(L)]                        # grid[hi] has none (unless lo == hi)
    for j in range(L):
        if lo[j] is not None and has(j, len(grid) - 1):
            lo[j] = len(grid) - 1
    while True:
        todo = [j for j in range(L) if lo[j] is not None and hi[j] - lo[j] > 1]
        if not todo:
            break
        mids = {j: (lo[j] + hi[j]) // 2 for j in todo}
        run([(j, grid[m]) for j, m in mids.items()])
        for j, m in mids.items():
            if has(j, m):
                lo[j] = m
            else:
                hi[j] = m
    limit = [None if i is None else grid[i] for i in lo]
    return LimitResult(grid, search, limit, [None] * L, evaluated, es.family.size)
