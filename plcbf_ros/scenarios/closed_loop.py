"""Generic closed-loop episode: world + nominal planner + (optional) safety filter, no ROS.

The same functions are used by the evaluation CLIs and wrapped by the ROS nodes.
"""
from __future__ import annotations

import dataclasses
import time

import numpy as np

from ..core.snapshot import make_snapshot
from ..core.status import Status


@dataclasses.dataclass
class Episode:
    """Recorded closed loop. Arrays are per control step (T steps, T + 1 states)."""

    states: np.ndarray
    u_nom: np.ndarray
    u: np.ndarray
    selected: np.ndarray
    status: np.ndarray
    H: np.ndarray
    intervention: np.ndarray
    filter_ms: np.ndarray
    clearance: np.ndarray
    collided: bool
    policy_names: tuple
    failure: str | None = None          # world.failure() reason that ended the episode, if any
    perceived: np.ndarray | None = None  # (T, n) the state estimates planner and filter were given (perception)

    def summary(self) -> dict:
        ms = self.filter_ms[1:] if len(self.filter_ms) > 1 else self.filter_ms   # first call compiles
        return {
            "steps": int(len(self.u)),
            "collided": bool(self.collided),
            "failure": self.failure,
            "min_clearance_m": float(np.min(self.clearance)),
            "interventions": int(np.sum(self.intervention > 1e-9)),
            "max_intervention": float(np.max(self.intervention, initial=0.0)),
            "fallback_steps": int(np.sum(self.status != int(Status.OK))),
            "filter_ms_p50": float(np.percentile(ms, 50)) if len(ms) else 0.0,
            "filter_ms_p99": float(np.percentile(ms, 99)) if len(ms) else 0.0,
            "selected_counts": {name: int(np.sum(self.selected == i)) for i, name in enumerate(self.policy_names)},
        }


def run_episode(world, planner, safety_filter=None, steps: int = 400, stop_on_collision: bool = True,
                on_step=None, perception=None) -> Episode:
    """Simulate ``steps`` control steps of length world.dt (stops at the first failure when
    stop_on_collision).

    world: has ``x0``, ``dt``, ``step(x, u)``, ``visible_obstacles(x, t)``, ``friction(x)``, ``clearance(x, t)``
      and optionally ``failure(x, t) -> reason | None`` (collision, off road, loss of control).
    planner: ``command(x, t, mu) -> u_nom`` (mu: the world's friction estimate); if it has a
      ``plan`` attribute (K, m) after the call, that plan is passed to the filter (nominal policy), and
      likewise a ``path`` attribute (W, d): its waypoints, the current target last.
    safety_filter: a SafetyFilter (or None for the unfiltered nominal).
    on_step: optional callback (k, x, info) after each filter step (info = FilterInfo; x the true state).
    perception: optional scenarios.perception.Perception: planner and filter get its estimates of state,
      obstacles and friction instead of the truth; the world, its failures and the recorded states stay true.
    """
    x = np.array(world.x0, dtype=float)
    xs, unom, us, sel, stat, Hs, interv, ms, clear = [x.copy()], [], [], [], [], [], [], [], [world.clearance(x, 0.0)]
    collided = clear[0] < 0
    failure_of = getattr(world, "failure", None)
    first_failure = "collision" if collided else None
    names = safety_filter.policy_names if safety_filter is not None else ("none",)
    perceived = []
    for k in range(steps):
        t = k * world.dt
        if perception is None:
            x_hat, mu_hat = x, world.friction(x)
            obs_hat = world.visible_obstacles(x, t) if safety_filter is not None else None
        else:
            x_hat, obs_hat, mu_hat = perception.observe(x, world.visible_obstacles(x, t), world.friction(x))
            perceived.append(np.asarray(x_hat, float))
        u_nom = np.asarray(planner.command(x_hat, t, mu_hat), float)
        plan = getattr(planner, "plan", None)
        path = getattr(planner, "path", None)
        if safety_filter is None:
            u, s, H, i_sel, dt_ms = u_nom, int(Status.OK), np.zeros(1), 0, 0.0
        else:
            snap = make_snapshot(obs_hat, mu_hat, safety_filter.spec.max_obstacles,
                                 reference_position=np.asarray(x_hat)[list(safety_filter.spec.model.position_indices)])
            t0 = time.perf_counter()
            u, info = safety_filter.step(x_hat, snap, u_nom, plan, path)
            dt_ms = (time.perf_counter() - t0) * 1e3
            s, H, i_sel = int(info.status), np.asarray(info.H), int(info.selected)
            if on_step is not None:
                on_step(k, x, info)
        if perception is not None:
            perception.applied(u)
        x = world.step(x, u)
        c = world.clearance(x, t + world.dt)
        xs.append(x.copy()); unom.append(u_nom); us.append(np.asarray(u)); sel.append(i_sel); stat.append(s)
        Hs.append(H); interv.append(float(np.linalg.norm(np.asarray(u) - u_nom))); ms.append(dt_ms); clear.append(c)
        reason = failure_of(x, t + world.dt) if failure_of is not None else ("collision" if c < 0 else None)
        if c < 0:
            collided = True
        if reason is not None:
            first_failure = first_failure or reason
            if stop_on_collision:
                break
    return Episode(np.array(xs), np.array(unom), np.array(us), np.array(sel), np.array(stat), np.array(Hs),
                   np.array(interv), np.array(ms), np.array(clear), bool(collided), tuple(names), first_failure,
                   np.array(perceived) if perception is not None else None)
