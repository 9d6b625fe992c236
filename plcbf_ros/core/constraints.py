"""Constraint function h(x, t; snapshot) whose 0-superlevel set is the perceived safe set (eq. 6).

h is the hard minimum of
  * moving disks/spheres: ||p - c_o(t)|| - (r_o + r_robot), obstacle at rollout time t predicted at
    constant velocity, c_o(t) = p_o + v_o t, optionally mirrored once at the walls of an
    ``obstacle_box`` [x_lo, x_hi, y_lo, y_hi] (c < lo -> 2 lo - c, c > hi -> 2 hi - c: obstacles that
    bounce off known walls, as in the warehouse),
  * half-planes n . p >= offset + r_robot (road edges, walls),
  * state bounds lower_j <= x_j <= upper_j (e.g. |beta| <= 45 deg), unused with +-inf.
With perception error bounds (``error_bound`` [e_x, e_o, e_v, s], ``make_error_bound``) every obstacle term
is lowered by e_x + e_o + e_v t and every half-plane term by e_x (the robust margin, ``error_margin``); with
s = 1 (map obstacles exact) an obstacle row with zero velocity is lowered by e_x only.
A hard min is used on purpose: a smooth min (log-sum-exp) over-estimates the min and
must never certify safety.

Derivatives: h has a custom forward-mode rule. The tangent of a hard min is the tangent of the active
(minimising) term, so only that term is differentiated, analytically, instead of all M + K + 2n terms
(JAX's rule for min differentiates every term and averages over ties). At an exact tie the first
minimising term is used (a valid one-sided derivative). Derivatives flow through x and t only, not
through the obstacle rows or the constraint parameters.
"""
from __future__ import annotations

import functools
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .snapshot import Snapshot

# Value standing in for "no constraint" (masked rows); finite so that gradients stay finite.
FAR = 1.0e6


class ConstraintParams(NamedTuple):
    """Traced constraint parameters.

    Attributes:
      robot_radius: () robot radius added to every obstacle and half-plane.
      halfplanes: (K, 4) rows [nx, ny, nz, offset]: n . p - offset - r_robot >= 0, n unit.
      halfplane_mask: (K,) bool.
      state_lower, state_upper: (n,) state bounds (use -inf/+inf for none); both None when no
        bound is finite (the 2n terms are then left out of h at trace time).
      obstacle_box: (4,) [x_lo, x_hi, y_lo, y_hi] walls the predicted obstacles bounce off, or None.
      frontier: (4,) [R_s, v_u, r_u, tau] of the sensing frontier (``frontier_value``), or None (full
        knowledge: what is not in the snapshot does not exist).
      error_bound: (4,) [e_x, e_o, e_v, s] perception error bounds of the robust margin (``error_margin``;
        s = 1: rows with zero velocity are map obstacles, exact), or None (exact perception).
    """

    robot_radius: jnp.ndarray
    halfplanes: jnp.ndarray
    halfplane_mask: jnp.ndarray
    state_lower: jnp.ndarray
    state_upper: jnp.ndarray
    obstacle_box: jnp.ndarray = None
    frontier: jnp.ndarray = None
    error_bound: jnp.ndarray = None


def make_constraint_params(n: int, robot_radius: float = 0.0, halfplanes=None,
                           state_lower=None, state_upper=None, obstacle_box=None, sensing_range: float = 0.0,
                           unseen_obstacle_speed: float = 0.0, unseen_obstacle_radius: float = 0.0,
                           unseen_obstacle_window: float = np.inf, position_error_bound: float = 0.0,
                           obstacle_position_error_bound: float = 0.0,
                           obstacle_velocity_error_bound: float = 0.0,
                           map_obstacles_exact: bool = False) -> ConstraintParams:
    """Build ConstraintParams from plain lists (validated here, before jit).

    sensing_range > 0 adds the sensing frontier (``frontier_value``) with the assumed speed and radius of
    obstacles the snapshot does not contain and the window tau [s] of rollout time it covers (inf: the
    whole horizon); 0 leaves it out (every obstacle is in the snapshot). The three error bounds and
    map_obstacles_exact set the robust margin (``make_error_bound``; all bounds 0: none)."""
    hp = np.zeros((0, 4)) if halfplanes is None or len(halfplanes) == 0 else np.asarray(halfplanes, float)
    if hp.ndim != 2 or hp.shape[1] != 4:
        raise ValueError(f"halfplanes: each entry must be [nx, ny, nz, offset], got shape {hp.shape}")
    norms = np.linalg.norm(hp[:, :3], axis=1) if hp.size else np.zeros(0)
    if np.any(norms < 1e-9):
        raise ValueError("halfplanes: normal vector must be non-zero")
    if hp.size:
        hp = np.concatenate([hp[:, :3] / norms[:, None], hp[:, 3:] / norms[:, None]], axis=1)
    mask = np.ones(hp.shape[0], dtype=bool)
    if hp.shape[0] == 0:  # keep one masked row so shapes are never empty
        hp, mask = np.array([[1.0, 0.0, 0.0, 0.0]]), np.zeros(1, dtype=bool)
    lo = np.full(n, -np.inf) if state_lower is None else np.asarray(state_lower, float)
    hi = np.full(n, np.inf) if state_upper is None else np.asarray(state_upper, float)
    if lo.shape != (n,) or hi.shape != (n,):
        raise ValueError(f"state_lower/state_upper must have {n} entries")
    if robot_radius < 0:
        raise ValueError("robot_radius must be >= 0")
    box = None
    if obstacle_box is not None:
        try:
            box = np.asarray(obstacle_box, float)
        except (TypeError, ValueError):
            raise ValueError(f"obstacle_box: must be 4 numbers [x_lo, x_hi, y_lo, y_hi], got {obstacle_box!r}") from None
        if box.shape != (4,) or not np.all(np.isfinite(box)) or box[0] >= box[1] or box[2] >= box[3]:
            raise ValueError(f"obstacle_box: must be [x_lo, x_hi, y_lo, y_hi] with lo < hi, got {obstacle_box!r}")
        box = jnp.asarray(box)
    frontier = make_frontier(sensing_range, unseen_obstacle_speed, unseen_obstacle_radius, unseen_obstacle_window,
                             robot_radius)
    errors = make_error_bound(position_error_bound, obstacle_position_error_bound, obstacle_velocity_error_bound,
                              map_obstacles_exact)
    if not np.any(np.isfinite(lo)) and not np.any(np.isfinite(hi)):
        return ConstraintParams(jnp.asarray(float(robot_radius)), jnp.asarray(hp), jnp.asarray(mask), None, None, box,
                                frontier, errors)
    return ConstraintParams(jnp.asarray(float(robot_radius)), jnp.asarray(hp), jnp.asarray(mask),
                            jnp.asarray(lo), jnp.asarray(hi), box, frontier, errors)


def make_error_bound(position: float, obstacle_position: float, obstacle_velocity: float,
                     map_obstacles_exact: bool = False):
    """(4,) [e_x, e_o, e_v, s] of the robust margin (s = 1.0 when map obstacles are exact), or None when the
    three bounds are 0; raises ValueError naming the key."""
    for key, v in (("position_error_bound", position), ("obstacle_position_error_bound", obstacle_position),
                   ("obstacle_velocity_error_bound", obstacle_velocity)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{key}: must be a finite number >= 0, got {v!r}")
    if not isinstance(map_obstacles_exact, (bool, np.bool_)):
        raise ValueError(f"map_obstacles_exact: must be true or false, got {map_obstacles_exact!r}")
    if position == 0 and obstacle_position == 0 and obstacle_velocity == 0:
        return None
    return jnp.asarray([float(position), float(obstacle_position), float(obstacle_velocity),
                        1.0 if map_obstacles_exact else 0.0])


def obstacle_error_weight(obstacles, cp: ConstraintParams):
    """(M,) 1 where the robust margin's obstacle errors (e_o, e_v t) apply to a row, 0 where they do not:
    with map obstacles exact (error_bound[3] = 1) a row with zero velocity is a map obstacle."""
    moving = jnp.any(jnp.asarray(obstacles)[:, 3:6] != 0.0, axis=1)
    return jnp.where(moving, 1.0, 1.0 - cp.error_bound[3])


def error_margin(t, cp: ConstraintParams, obstacles):
    """(obstacle margin (..., M), half-plane margin) at snapshot time t (() or (S,)) of the robust margin
    (perception errors).

    With the robot's rollout positions within e_x of the true ones (its position estimate's error plus what
    the state error does to the rollout over the horizon, e.g. + e_vel / kp_v for a velocity loop of gain
    kp_v) and each obstacle's position within e_o and velocity within e_v of the estimate, the true
    obstacle centre at t is within e_o + e_v t of the predicted c(t) (constant velocity), so by the
    triangle inequality
        ||p_true(t) - c_true(t)|| - r - r_robot >= ||p(t) - c(t)|| - r - r_robot - (e_x + e_o + e_v t)
    and for a half-plane n . p_true - offset - r_robot >= n . p - offset - r_robot - e_x (n unit). Lowering
    each term by its margin makes H_T > 0 on the estimates imply H_T > 0 for the truth. A map obstacle
    (exact centre, zero velocity; ``obstacle_error_weight``) needs e_x only. (0, 0) without bounds. A
    mirrored prediction (obstacle_box) keeps the bound: a reflection is a 1-Lipschitz map."""
    if cp.error_bound is None:
        return 0.0, 0.0
    e = cp.error_bound
    w = obstacle_error_weight(obstacles, cp)
    t = jnp.asarray(t)
    return e[0] + (e[1] + e[2] * t[..., None]) * w, e[0]


def make_frontier(sensing_range, speed, radius, window, robot_radius):
    """(4,) [R_s, v_u, r_u, tau] or None when sensing_range is 0; raises ValueError naming the key."""
    for key, v in (("sensing_range", sensing_range), ("unseen_obstacle_speed", speed),
                   ("unseen_obstacle_radius", radius)):
        if not (np.isfinite(v) and v >= 0):
            raise ValueError(f"{key}: must be a finite number >= 0, got {v!r}")
    if not window > 0:
        raise ValueError(f"unseen_obstacle_window: must be > 0 s (inf: the whole horizon), got {window!r}")
    if sensing_range == 0:
        return None
    if not sensing_range > robot_radius + radius:
        raise ValueError(f"sensing_range: {sensing_range:g} m must exceed robot_radius + unseen_obstacle_radius "
                         f"({robot_radius + radius:g} m), else no state is safe from an unseen obstacle")
    return jnp.asarray([float(sensing_range), float(speed), float(radius), float(window)])


def frontier_value(p, t, origin, cp: ConstraintParams):
    """Clearance from the reach of unseen obstacles (the sensing-frontier constraint).

    An obstacle of radius r <= r_u not in the snapshot taken at ``origin`` had its surface farther than
    R_s from origin; moving at speed <= v_u its centre c satisfies ||c(t) - origin|| > R_s + r - v_u t.
    The robot at p is clear of it (||p - c|| >= r + r_robot) whenever
        h_F(p, t) = R_s - ||p - origin|| - v_u t - r_u - r_robot >= 0
    (triangle inequality; with surface-distance sensing the obstacle's own radius cancels, so r_u = 0;
    r_u is the largest radius of obstacles a centre-distance sensor misses). Not masked by the window.
    """
    R, v, r_u = cp.frontier[0], cp.frontier[1], cp.frontier[2]
    return R - _safe_norm(p - origin) - v * t - r_u - cp.robot_radius


def in_window(t_rel, cp: ConstraintParams):
    """True where rollout time t_rel (from the rollout's own start) is inside the frontier window tau."""
    return t_rel <= cp.frontier[3] + 1e-9


def _safe_norm(v):
    """Euclidean norm with a finite gradient at 0."""
    sq = jnp.sum(v * v, axis=-1)
    safe = jnp.where(sq > 1e-18, sq, 1.0)
    return jnp.where(sq > 1e-18, jnp.sqrt(safe), 0.0)


def constraint_terms(x, t, snapshot: Snapshot, cp: ConstraintParams, position_indices):
    """All constraint values at state x (n,) and rollout time t (); returns (M + K [+ 2n],)."""
    p = x[jnp.asarray(position_indices)]
    d = p.shape[0]
    centres = predicted_centres(snapshot.obstacles, t, d, cp.obstacle_box)[0]
    m_obs, m_hp = error_margin(t, cp, snapshot.obstacles)
    h_obs = _safe_norm(p[None, :] - centres) - snapshot.obstacles[:, 6] - cp.robot_radius - m_obs
    h_obs = jnp.where(snapshot.obstacle_mask, h_obs, FAR)
    h_hp = cp.halfplanes[:, :d] @ p - cp.halfplanes[:, 3] - cp.robot_radius - m_hp
    h_hp = jnp.where(cp.halfplane_mask, h_hp, FAR)
    if cp.state_lower is None:
        return jnp.concatenate([h_obs, h_hp])
    h_lo = jnp.where(jnp.isfinite(cp.state_lower), x - cp.state_lower, FAR)
    h_hi = jnp.where(jnp.isfinite(cp.state_upper), cp.state_upper - x, FAR)
    return jnp.concatenate([h_obs, h_hp, h_lo, h_hi])


def h_on_samples(X, ts, snapshot: Snapshot, cp: ConstraintParams, position_indices):
    """h(x, t) of constraints.h (without the frontier) for many samples at once: X (S, B, n) states at
    the rollout times ts (S,) -> (S, B).

    The same terms and arithmetic as ``constraint_terms`` (the value agrees with ``h`` to rounding), laid
    out for speed: the obstacle centres are predicted once per time, and each obstacle, half-plane and
    bound is one elementwise term over the (S, B) samples, min-reduced as it goes (XLA fuses the terms
    into one loop; the (S, B, M) tensor of a vmapped ``h`` is never formed). Not differentiated."""
    idx = tuple(position_indices)
    d = len(idx)
    centres = jax.vmap(lambda t: predicted_centres(snapshot.obstacles, t, d, cp.obstacle_box)[0])(ts)   # (S, M, d)
    obstacles, mask = jnp.asarray(snapshot.obstacles), jnp.asarray(snapshot.obstacle_mask)
    coords = [X[..., i] for i in idx]
    value = jnp.full(X.shape[:-1], FAR, X.dtype)
    m_obs, m_hp = error_margin(ts, cp, obstacles)                                         # (S, M) or ()
    for j in range(obstacles.shape[0]):
        radius = cp.robot_radius + (m_obs[:, j][:, None] if cp.error_bound is not None else 0.0)  # (S, 1) or ()
        sq = sum((c - centres[:, j, a][:, None]) ** 2 for a, c in enumerate(coords))
        safe = jnp.where(sq > 1e-18, sq, 1.0)
        dist = jnp.where(sq > 1e-18, jnp.sqrt(safe), 0.0)
        value = jnp.minimum(value, jnp.where(mask[j], dist - obstacles[j, 6] - radius, FAR))
    for j in range(cp.halfplanes.shape[0]):
        row = cp.halfplanes[j]
        lin = sum(row[a] * c for a, c in enumerate(coords))
        value = jnp.minimum(value, jnp.where(cp.halfplane_mask[j], lin - row[3] - cp.robot_radius - m_hp, FAR))
    if cp.state_lower is not None:
        for i in range(X.shape[-1]):
            value = jnp.minimum(value, jnp.where(jnp.isfinite(cp.state_lower[i]), X[..., i] - cp.state_lower[i], FAR))
            value = jnp.minimum(value, jnp.where(jnp.isfinite(cp.state_upper[i]), cp.state_upper[i] - X[..., i], FAR))
    return value


def predicted_centres(obstacles, t, d: int, box=None):
    """(centres (M, d), dc/dt (M, d)) at time t: constant velocity, mirrored once at the box walls."""
    obstacles = jnp.asarray(obstacles)
    c = obstacles[..., :d] + t * obstacles[..., 3:3 + d]
    v = obstacles[..., 3:3 + d]
    if box is None:
        return c, v
    lo = jnp.concatenate([box[0::2], jnp.full(d - 2, -jnp.inf)])[:d]
    hi = jnp.concatenate([box[1::2], jnp.full(d - 2, jnp.inf)])[:d]
    below, above = c < lo, c > hi
    c = jnp.where(below, 2.0 * lo - c, jnp.where(above, 2.0 * hi - c, c))
    return c, jnp.where(below | above, -v, v)


def h(x, t, snapshot: Snapshot, cp: ConstraintParams, position_indices, origin=None, t_rel=None):
    """h(x, t) = hard min of all constraint terms (paper eq. 2, 6).

    With a sensing frontier (cp.frontier) also min(., h_F) inside the window: ``origin`` (d,) is where
    the snapshot was taken (the step's state; required then), ``t_rel`` the rollout's own time for the
    window (default t)."""
    t = jnp.asarray(t, x.dtype)
    value = _hard_min(tuple(position_indices), x, t, snapshot, cp)
    if cp.frontier is None:
        return value
    if origin is None:
        raise ValueError("constraints.h: a sensing frontier (sensing_range > 0) needs the snapshot's origin")
    p = x[jnp.asarray(position_indices)]
    hf = frontier_value(p, t, jax.lax.stop_gradient(origin), cp)
    return jnp.minimum(value, jnp.where(in_window(t if t_rel is None else t_rel, cp), hf, FAR))


@functools.partial(jax.custom_jvp, nondiff_argnums=(0,))
def _hard_min(position_indices, x, t, snapshot, cp):
    return jnp.min(constraint_terms(x, t, snapshot, cp, position_indices))


@_hard_min.defjvp
def _hard_min_jvp(position_indices, primals, tangents):
    """Tangent of the active term only (obstacle: e . (dp - c'(t) dt) - e_v dt; half-plane: n . dp; bound:
    +-dx_i)."""
    x, t, snapshot, cp = primals
    dx, dt_ = tangents[0], tangents[1]
    terms = constraint_terms(x, t, snapshot, cp, position_indices)
    j = jnp.argmin(terms)
    value = terms[j]
    idx = jnp.asarray(position_indices)
    p, dp = x[idx], dx[idx]
    d = p.shape[0]
    M, K = snapshot.obstacles.shape[0], cp.halfplanes.shape[0]
    jo = jnp.clip(j, 0, M - 1)
    obstacles, obstacle_mask = jnp.asarray(snapshot.obstacles), jnp.asarray(snapshot.obstacle_mask)
    centre, rate = predicted_centres(obstacles[jo], t, d, cp.obstacle_box)
    diff = p - centre
    dist = _safe_norm(diff)
    e = jnp.where(dist > 0, diff / jnp.where(dist > 0, dist, 1.0), 0.0)
    d_obs = jnp.dot(e, dp - dt_ * rate)
    if cp.error_bound is not None:
        d_obs = d_obs - cp.error_bound[2] * obstacle_error_weight(obstacles, cp)[jo] * dt_   # the margin's e_v t
    d_obs = jnp.where(obstacle_mask[jo], d_obs, 0.0)
    jh = jnp.clip(j - M, 0, K - 1)
    d_hp = jnp.where(jnp.asarray(cp.halfplane_mask)[jh], jnp.dot(jnp.asarray(cp.halfplanes)[jh, :d], dp), 0.0)
    tangent = jnp.where(j < M, d_obs, d_hp)
    if cp.state_lower is not None:
        n = x.shape[0]
        jl = jnp.clip(j - M - K, 0, n - 1)
        ju = jnp.clip(j - M - K - n, 0, n - 1)
        d_lo = jnp.where(jnp.isfinite(jnp.asarray(cp.state_lower)[jl]), dx[jl], 0.0)
        d_hi = jnp.where(jnp.isfinite(jnp.asarray(cp.state_upper)[ju]), -dx[ju], 0.0)
        tangent = jnp.where(j < M + K, tangent, jnp.where(j < M + K + n, d_lo, d_hi))
    return value, tangent
