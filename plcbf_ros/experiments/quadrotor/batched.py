"""Batched Monte Carlo of the warehouse quadrotor (Table II): every trial of a row in one vmapped filter call.

Per control step, each trial's world (obstacle motion, 13 m sensing) and waypoint planner advance on
the host exactly as ``closed_loop.run_episode`` does for one trial (NumPy, cheap), and the filters of
all trials run as ONE jitted, vmapped step (methods.batch.batched_step with per-robot snapshots and
paths): the per-step dispatch and scan overhead that dominates a single 12-state step is paid once per
batch instead of once per trial. A trial that collides is frozen (its row is still computed, its
result no longer changes). Results are TrialResults, the same as the per-trial runner's, so the table
code is shared; ``ms`` holds the batch step time divided by the batch size (the amortised cost).
"""
from __future__ import annotations

import time
from pathlib import Path

import numpy as np


def run_row(method: str, fallback: str, trials, seed: int, steps: int, sensing: float, config_dir,
            perception: dict | None = None) -> list:
    """TrialResults of trials ``trials`` (iterable of ints) of one Table II row, batched. ``perception``: a
    perception spec (experiments/perception_spec.py): planners and filters get each trial's estimates (its
    own seeded Perception), the worlds stay true; a fallback ending in ``+robust`` adds the spec's margin."""
    from ...core.snapshot import make_snapshot
    from ...core.status import Status
    from ...scenarios.quadrotor import WarehouseWorld, WaypointPlanner
    from ...methods.batch import PerRobot, batched_step
    from ..perception_spec import episode_perception, robust_overrides, split_robust
    from .trial import TrialResult, filter_for, route_progress

    trials = list(trials)
    own, robust = split_robust(fallback)
    filt = filter_for(method, own, Path(config_dir), robust_overrides(perception, robust))
    spec = filt.spec
    B, cap, pos = len(trials), spec.max_obstacles, list(spec.model.position_indices)
    worlds = [WarehouseWorld.sampled(np.random.default_rng([seed, t]), sensing_range=sensing) for t in trials]
    percs = [episode_perception(perception, w, seed, t, spec.model) for w, t in zip(worlds, trials)]
    X_hat = np.zeros((B, spec.model.n))
    planners = [WaypointPlanner(waypoints=w.waypoints) for w in worlds]
    X = np.stack([np.array(w.x0, float) for w in worlds])
    init, step = batched_step(filt)
    state = init(B)
    done = np.zeros(B, bool)                    # collided: frozen
    n_steps = np.zeros(B, int)
    lost = np.zeros(B, int)
    qp_fb = np.zeros(B, int)
    first_lost = np.full(B, -1)
    min_clear = np.array([w.clearance(x, 0.0) for w, x in zip(worlds, X)])
    failure = [None if c >= 0 else "collision" for c in min_clear]
    max_sensed, dropped, nearest = np.zeros(B, int), np.zeros(B, int), np.full(B, np.inf)
    ms = []
    speed_sum = np.zeros(B)
    fallback_steps = np.zeros(B, int)
    goal_step = np.full(B, -1)
    U_nom = np.zeros((B, spec.model.m))
    snaps, paths, path_lens = [None] * B, np.zeros((B, spec.max_path, len(pos))), np.zeros(B, np.int32)
    for k in range(steps):
        t = k * worlds[0].dt
        for b in np.flatnonzero(~done):
            w, x = worlds[b], X[b]
            obs, mu = w.visible_obstacles(x, t), w.friction(x)
            x_hat, obs_hat, mu_hat = (x, obs, mu) if percs[b] is None else percs[b].observe(x, obs, mu)
            X_hat[b] = x_hat
            U_nom[b] = planners[b].command(x_hat, t, mu_hat)
            paths[b], path_lens[b] = filt._path_arrays(planners[b].path)
            snaps[b] = make_snapshot(obs_hat, mu_hat, cap, reference_position=np.asarray(x_hat)[pos])
            max_sensed[b] = max(max_sensed[b], int(np.sum(w.sensed_mask(x, t))))
            if len(obs) > cap:
                d = np.sort(np.hypot(obs[:, 0] - x[0], obs[:, 1] - x[1]) - obs[:, 6])
                dropped[b] += 1
                nearest[b] = min(nearest[b], float(d[cap]))
        snap = type(snaps[0])(*(np.stack(leaf) for leaf in zip(*snaps)))
        t0 = time.perf_counter()
        U, H, status, state = step(state, X_hat if any(p is not None for p in percs) else X, U_nom,
                                   PerRobot(snap, paths, path_lens))
        U, H, status = np.asarray(U), np.asarray(H), np.asarray(status)
        ms.append((time.perf_counter() - t0) * 1e3 / B)
        for b in np.flatnonzero(~done):
            no_cert = not np.any(H[b] > 0)
            lost[b] += no_cert
            if no_cert and first_lost[b] < 0:
                first_lost[b] = k
            qp_fb[b] += (not no_cert) and int(status[b]) == int(Status.QP_INFEASIBLE)
            fallback_steps[b] += int(status[b]) != int(Status.OK)
            if percs[b] is not None:
                percs[b].applied(U[b])
            X[b] = worlds[b].step(X[b], U[b])
            n_steps[b] += 1
            speed_sum[b] += float(np.hypot(X[b][3], X[b][4]))
            if goal_step[b] < 0 and worlds[b].goal_reached(X[b]):
                goal_step[b] = k
            c = worlds[b].clearance(X[b], t + worlds[b].dt)
            min_clear[b] = min(min_clear[b], c)
            reason = worlds[b].failure(X[b], t + worlds[b].dt)
            if reason is not None:
                failure[b] = failure[b] or reason
                done[b] = True
        if done.all():
            break
    step_ms = [float(v) for v in ms[1:]]           # the first call compiles
    out = []
    for b, t in enumerate(trials):
        # the definitions of the per-trial runner (trial.progress_fields), from the running sums
        prog = {"waypoints_reached": int(planners[b].wp_idx) - 1 + int(goal_step[b] >= 0),
                "progress_m": route_progress(worlds[b].waypoints, planners[b].wp_idx, X[b]),
                "mean_speed": float(speed_sum[b] / max(n_steps[b], 1)), "fallback_steps": int(fallback_steps[b]),
                "goal_step": int(goal_step[b])}
        out.append(TrialResult(method, fallback, t, failure[b], int(lost[b]), int(qp_fb[b]), int(n_steps[b]),
                               step_ms, float(min_clear[b]), [float(v) for v in X[b][:2]], int(planners[b].wp_idx),
                               int(max_sensed[b]), int(dropped[b]), float(nearest[b]), int(first_lost[b]), **prog))
    return out
