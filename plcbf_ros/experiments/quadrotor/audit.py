"""The collision audit (experiments/audit.py) for the warehouse quadrotor: its adapter, the maneuver
family and the recorded rerun of a failed trial.

Maneuver family (two stages, ``two_stage_family``): track the planar velocity s1 (cos h1, sin h1) for t1,
then s2 (cos h2, sin h2) until the end of the horizon; h1 on 24 headings (15 deg), s1 in {1, 2, 3, 4, 5}
m/s or hover (s1 = 0), t1 in {0.5, 1.0, 1.5, 2.0} s, h2 on 16 headings (22.5 deg), s2 in {1.5, 3, 4.5}
m/s or hover: 121 x 4 x 49 = 23 716 maneuvers. The velocity is tracked by the attitude loop of
policies/quadrotor.py with gains that make it stable, a_xy = kp_v (v_des - v_xy) saturated at
a_max = 8 m/s^2, kp_v = 2, k_ang = 25, kd_ang = 8 (the linearised loop s^3 + kd_ang s^2 + k_ang s +
k_ang kp_v is stable iff kd_ang > kp_v; the library's kp_v = 7 > kd_ang = 4 is not), and the motor
forces are clipped to the input box by the true model (WarehouseWorld.step: the exact ZOH).

The true future: every obstacle (16 pillars, 45 dynamic, sensed or not) at every step, from the world's
own propagation (WarehouseWorld.obstacles_at); a state fails when the airframe (radius 1.0 m, no
margin) overlaps one.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from ..audit import ManeuverFamily, TrialRecord, audit_trial

MANEUVER_GAINS = {"kp_v": 2.0, "a_max": 8.0, "k_ang": 25.0, "kd_ang": 8.0, "kp_z": 4.0, "kd_z": 3.0}


def accel_to_input_batch(X, A, gains=MANEUVER_GAINS):
    """Vectorised attitude loop (policies/quadrotor.accel_to_input for M states): X (M, 12), A (M, 2) -> U (M, 4)."""
    from ...models.quadrotor import QuadrotorParams, wrench_matrix

    p = QuadrotorParams()
    n = np.hypot(A[:, 0], A[:, 1])
    A = A * np.minimum(1.0, gains["a_max"] / np.maximum(n, 1e-12))[:, None]
    az = -gains["kp_z"] * X[:, 2] - gains["kd_z"] * X[:, 5]
    th_des, ph_des = A[:, 0] / p.g, -A[:, 1] / p.g
    k, kd = gains["k_ang"], gains["kd_ang"]
    W = np.stack([p.mass * az, p.Iy * (k * (th_des - X[:, 7]) - kd * X[:, 10]),
                  p.Ix * (k * (ph_des - X[:, 6]) - kd * X[:, 9]), p.Iz * (k * (0.0 - X[:, 8]) - kd * X[:, 11])], axis=1)
    return W @ np.linalg.inv(wrench_matrix(p)).T


def two_stage_family(dt: float, headings1=24, speeds1=(1.0, 2.0, 3.0, 4.0, 5.0), switch_s=(0.5, 1.0, 1.5, 2.0),
                     headings2=16, speeds2=(1.5, 3.0, 4.5), gains=MANEUVER_GAINS) -> ManeuverFamily:
    """The two-stage velocity maneuvers of the module docstring (hover included in both stages)."""
    def stage(nh, speeds):
        h = [2.0 * np.pi * i / nh for i in range(nh)]
        return [(0.0, 0.0)] + [(hh, s) for s in speeds for hh in h]

    s1, s2 = stage(headings1, speeds1), stage(headings2, speeds2)
    rows = np.array([(a[0], a[1], t, b[0], b[1]) for a in s1 for t in switch_s for b in s2])
    h1, v1, t1, h2, v2 = rows.T
    V1 = np.stack([v1 * np.cos(h1), v1 * np.sin(h1)], 1)
    V2 = np.stack([v2 * np.cos(h2), v2 * np.sin(h2)], 1)
    j1 = np.round(t1 / dt).astype(int)

    def control(X, j):
        v_des = np.where((j < j1)[:, None], V1, V2)
        return accel_to_input_batch(X, gains["kp_v"] * (v_des - X[:, 3:5]), gains)

    def describe(i):
        return (f"{v1[i]:g} m/s at {np.degrees(h1[i]):.0f} deg for {t1[i]:g} s, then {v2[i]:g} m/s at "
                f"{np.degrees(h2[i]):.0f} deg")

    return ManeuverFamily(len(rows), control, describe)


class QuadrotorAdapter:
    """The warehouse world as the audit sees it (experiments/audit.py's adapter interface)."""

    def __init__(self, world, horizon_steps: int, family: ManeuverFamily | None = None):
        self.world = world
        self.dt = world.dt
        self.horizon_steps = int(horizon_steps)
        self.family = family or two_stage_family(world.dt)
        self.n_static = len(world.static)
        self._obs: dict = {}

    def obstacles(self, k: int) -> np.ndarray:
        """(N, 7) every obstacle at step k, pillars first (the true future)."""
        if k not in self._obs:
            self._obs[k] = self.world.obstacles_at(k * self.dt)
        return self._obs[k]

    def step(self, X, U):
        u_max = self.world.params.u_max
        return X @ self.world.Ad.T + np.clip(U, -u_max, u_max) @ self.world.Bd.T

    def _overlap(self, P, k):
        o = self.obstacles(k)
        reach = o[:, 6] + self.world.robot_radius     # only obstacles that overlap the positions' bounding box
        lo, hi = P.min(axis=0), P.max(axis=0)
        near = np.all((o[:, :2] > lo - reach[:, None]) & (o[:, :2] < hi + reach[:, None]), axis=1)
        o = o[near]
        if not len(o):
            return np.zeros(len(P), bool)
        d = np.hypot(P[:, None, 0] - o[None, :, 0], P[:, None, 1] - o[None, :, 1]) - o[None, :, 6]
        return np.any(d < self.world.robot_radius, axis=1)

    def violated(self, X, k):
        return self._overlap(X[:, :2], k)

    def rollout_violated(self, rollouts, k):
        bad = np.zeros(len(rollouts), bool)
        for j in range(1, min(rollouts.shape[1], self.horizon_steps + 1)):
            bad |= self._overlap(rollouts[:, j, :2], k + j)
        return bad

    def label(self, i: int) -> str:
        return f"pillar {i}" if i < self.n_static else f"dynamic {i - self.n_static}"

    def hit_obstacle(self, x, k):
        o = self.obstacles(k)
        d = np.hypot(o[:, 0] - x[0], o[:, 1] - x[1]) - o[:, 6] - self.world.robot_radius
        i = int(np.argmin(d))
        return i, self.label(i)

    def sensed(self, i: int, x, k: int) -> bool:
        if i < self.n_static:
            return True                        # pillars are known
        return bool(self.world.sensed_mask(x, k * self.dt)[i - self.n_static])

    def sensed_set(self, x, k: int) -> frozenset:
        return frozenset(self.label(self.n_static + int(i)) for i in np.flatnonzero(self.world.sensed_mask(x, k * self.dt)))


def record_trial(method: str, fallback: str, trial: int, seed: int, steps: int, sensing: float, config_dir,
                 filt=None):
    """Rerun one trial with the per-trial runner's closed loop, recording what the audit needs.
    Returns (TrialRecord, world, filter's horizon steps)."""
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.quadrotor import WarehouseWorld, WaypointPlanner
    from .trial import filter_for

    filt = filt or filter_for(method, fallback, Path(config_dir))
    filt.reset()
    world = WarehouseWorld.sampled(np.random.default_rng([seed, trial]), sensing_range=sensing)
    planner = WaypointPlanner(waypoints=world.waypoints)
    rollouts = {}

    def on_step(k, x, info):
        rollouts[k] = filt.rollout_positions(info).astype(np.float32)

    ep = run_episode(world, planner, filt, steps=steps, stop_on_collision=True, on_step=on_step)
    rec = TrialRecord(str(trial), ep.states, ep.selected, np.asarray(ep.H, float).reshape(len(ep.status), -1),
                      tuple(filt.policy_names), rollouts, ep.failure or "none")
    return rec, world, int(filt.spec.horizon_steps), filt


def audit_row(method: str, fallback: str, trials, seed: int, steps: int, sensing: float, config_dir,
              progress=print) -> list:
    """The audits of the given (failed) trials of one Table II row."""
    import time

    out, filt = [], None
    for t in trials:
        t0 = time.perf_counter()
        rec, world, N, filt = record_trial(method, fallback, t, seed, steps, sensing, config_dir, filt)
        if rec.failure == "none":
            progress(f"  trial {t}: no failure on the rerun, skipped")
            continue
        a = audit_trial(QuadrotorAdapter(world, N), rec)
        progress(f"  trial {t}: {a['failure']} with {a['hit']} at step {a['impact_step']} -> {a['class']} "
                 f"({time.perf_counter() - t0:.1f} s)")
        out.append(a)
    return out
