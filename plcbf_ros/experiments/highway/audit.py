"""The collision audit (experiments/audit.py) for the highway with black ice: its adapter, the maneuver
family and the recorded rerun of a failed trial.

Maneuver family (two stages, ``two_stage_family``): hold the steering target delta1 and the torque
target tau1 for t1, then delta2 and tau2 until the end of the horizon, each tracked by the first-order
loops of the lane-keeping planner, u = [8 (delta_des - delta), 20 (tau_des - tau)], clipped to the
rate box by the true model; delta1 in {-20, -10, -5, 0, 5, 10, 20} deg, tau1 in {-4000, -2000, 0, 1000}
N m, t1 in {0.5, 1.0, 1.5} s, delta2 in {-10, -5, 0, 5, 10} deg, tau2 in {-4000, 0} N m: 840 maneuvers.
Integrated with the world's true dynamics (RK4 with the friction under each state, HighwayWorld.step,
vmapped). A state fails as the world's ``failure`` does: a collision with an obstacle (true geometry),
off the road, or loss of control. The filter's predicted rollouts are checked on their positions
(collision, off the road; the loss-of-control test needs the full state and is left out there).
"""
from __future__ import annotations

import math
from pathlib import Path

import numpy as np

from ..audit import ManeuverFamily, TrialRecord, audit_trial


def two_stage_family(dt: float, deltas1=(-20, -10, -5, 0, 5, 10, 20), taus1=(-4000.0, -2000.0, 0.0, 1000.0),
                     switch_s=(0.5, 1.0, 1.5), deltas2=(-10, -5, 0, 5, 10), taus2=(-4000.0, 0.0)) -> ManeuverFamily:
    rows = np.array([(math.radians(d1), t1, s, math.radians(d2), t2) for d1 in deltas1 for t1 in taus1
                     for s in switch_s for d2 in deltas2 for t2 in taus2])
    d1, ta1, s1, d2, ta2 = rows.T
    j1 = np.round(s1 / dt).astype(int)

    def control(X, j):
        first = j < j1
        d_des, t_des = np.where(first, d1, d2), np.where(first, ta1, ta2)
        return np.stack([8.0 * (d_des - X[:, 6]), 20.0 * (t_des - X[:, 7])], axis=1)

    def describe(i):
        return (f"delta {math.degrees(d1[i]):g} deg, tau {ta1[i]:g} N m for {s1[i]:g} s, then delta "
                f"{math.degrees(d2[i]):g} deg, tau {ta2[i]:g} N m")

    return ManeuverFamily(len(rows), control, describe)


class HighwayAdapter:
    """The highway world as the audit sees it (experiments/audit.py's adapter interface)."""

    def __init__(self, world, horizon_steps: int, family: ManeuverFamily | None = None):
        import jax

        self.world = world
        self.dt = world.dt
        self.horizon_steps = int(horizon_steps)
        self.family = family or two_stage_family(world.dt)
        self._step = jax.jit(jax.vmap(world._step))

    def _mu(self, P):
        w = self.world
        ice = np.hypot(P[:, 0] - w.ice_center[0], P[:, 1] - w.ice_center[1]) <= w.ice_radius
        return np.where(ice, w.mu_ice, w.mu_dry)

    def step(self, X, U):
        from ...models.vehicle import VehicleParams

        p = VehicleParams()
        U = np.clip(U, [-p.delta_rate_max, -p.tau_rate_max], [p.delta_rate_max, p.tau_rate_max])
        return np.asarray(self._step(X, U, self._mu(X[:, :2])))

    def _collides(self, P):
        o = self.world.obstacles
        d = np.hypot(P[:, None, 0] - o[None, :, 0], P[:, None, 1] - o[None, :, 1]) - o[None, :, 6]
        return np.any(d < self.world.robot_radius, axis=1)

    def violated(self, X, k):
        from ...scenarios.highway import BETA_MAX, R_MAX, ROAD_HALF_WIDTH, VEHICLE_HALF_WIDTH

        return (self._collides(X[:, :2]) | (np.abs(X[:, 1]) > ROAD_HALF_WIDTH - VEHICLE_HALF_WIDTH)
                | (np.abs(X[:, 4]) > BETA_MAX) | (np.abs(X[:, 3]) > R_MAX))

    def rollout_violated(self, rollouts, k):
        from ...scenarios.highway import ROAD_HALF_WIDTH, VEHICLE_HALF_WIDTH

        bad = np.zeros(len(rollouts), bool)
        for j in range(1, min(rollouts.shape[1], self.horizon_steps + 1)):
            P = rollouts[:, j, :2]
            bad |= self._collides(P) | (np.abs(P[:, 1]) > ROAD_HALF_WIDTH - VEHICLE_HALF_WIDTH)
        return bad

    def hit_obstacle(self, x, k):
        fail = self.world.failure(x, k * self.dt)
        if fail != "collision":
            return None, str(fail).replace("_", " ")
        i = int(np.argmin(self.world.surface_distances(x)))
        return i, f"obstacle {i}"

    def sensed(self, i: int, x, k: int) -> bool:
        return bool(self.world.surface_distances(x)[i] <= self.world.sensing_range)

    def sensed_set(self, x, k: int) -> frozenset:
        return frozenset(f"obstacle {i}" for i in np.flatnonzero(self.world.surface_distances(x)
                                                                  <= self.world.sensing_range))


def record_trial(method: str, fallback: str, trial: int, seed: int, steps: int, v_ref: float, planner_kind: str,
                 config_dir, filt=None):
    """Rerun one Table I trial (highway/trial.py's closed loop), recording what the audit needs."""
    from ...scenarios.closed_loop import run_episode
    from ...scenarios.highway import HighwayWorld, sample_layout
    from .trial import filter_for, planner, set_v_ref

    filt = filt or filter_for(method, fallback, Path(config_dir))
    filt.reset()
    world = HighwayWorld(obstacles=sample_layout(np.random.default_rng([seed, trial])), v0=v_ref)
    set_v_ref(filt, v_ref)
    rollouts = {}

    def on_step(k, x, info):
        rollouts[k] = filt.rollout_positions(info)

    ep = run_episode(world, planner(v_ref, planner_kind), filt, steps=steps, stop_on_collision=True, on_step=on_step)
    rec = TrialRecord(str(trial), ep.states, ep.selected, np.asarray(ep.H, float).reshape(len(ep.status), -1),
                      tuple(filt.policy_names), rollouts, ep.failure or "none")
    return rec, world, int(filt.spec.horizon_steps), filt


def audit_row(method: str, fallback: str, trials, seed: int, steps: int, v_ref: float, planner_kind: str, config_dir,
              progress=print) -> list:
    """The audits of the given (failed) trials of one Table I row."""
    out, filt = [], None
    for t in trials:
        rec, world, N, filt = record_trial(method, fallback, t, seed, steps, v_ref, planner_kind, config_dir, filt)
        if rec.failure == "none":
            progress(f"  trial {t}: no failure on the rerun, skipped")
            continue
        a = audit_trial(HighwayAdapter(world, N), rec)
        progress(f"  trial {t}: {a['failure']} ({a['hit']}) at step {a['impact_step']} -> {a['class']}")
        out.append(a)
    return out
