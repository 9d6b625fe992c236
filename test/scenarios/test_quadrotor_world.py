"""Warehouse quadrotor world (plcbf_ros/scenarios/quadrotor.py): enforced sensing in the closed loop,
obstacle sampling (shared/reference/quadrotor.md section 4) by an independent sampler and by its
statistics, the wall bounce step by step, clearance and collisions, the waypoint planner's switching,
and closed loops of the retrace baseline (PCBF) against a 16-heading PL-CBF library (Table II)."""
import math
import types
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.config import load_filter
from plcbf_ros.core.status import Status
from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.quadrotor import (WarehouseWorld, WaypointPlanner, propagate, sample_dynamic_obstacles)

REPO = Path(__file__).resolve().parents[2]
CFG = REPO / "config" / "quadrotor.yaml"
DT = 0.05
PILLARS = [(float(x), float(y)) for x in (20, 40, 60, 80) for y in (20, 40, 60, 80)]
START = (10.0, 10.0)
WAYPOINTS = np.array([(10, 10), (30, 10), (30, 30), (50, 30), (50, 50), (70, 50), (70, 70), (90, 70), (90, 90)],
                     float)


def row(x, y, vx=0.0, vy=0.0, r=2.4):
    return [x, y, 0.0, vx, vy, 0.0, r]


def brute_propagate(dyn, steps, dt=DT):
    """Step by step, one obstacle and one axis at a time: move by v dt, then flip the velocity
    component whose new coordinate is below 2 or above 98 (no clamping)."""
    out = [np.array(dyn, float).copy()]
    cur = [list(map(float, r)) for r in dyn]
    for _ in range(steps):
        for o in cur:
            for j in (0, 1):
                o[j] = o[j] + o[3 + j] * dt
            for j in (0, 1):
                if o[j] < 2.0 or o[j] > 98.0:
                    o[3 + j] = -o[3 + j]
        out.append(np.array(cur, float).reshape(-1, 7))
    return out


def np_AB():
    """Linear quadrotor of quadrotor.md section 1 in the order [x y z vx vy vz phi theta psi p q r]."""
    A, B = np.zeros((12, 12)), np.zeros((12, 4))
    for i in range(3):
        A[i, 3 + i] = A[6 + i, 9 + i] = 1.0
    A[3, 7], A[4, 6] = 9.8, -9.8
    B[5] = 1 / 3.0
    B[9] = [0.3 / 0.5, 0, -0.3 / 0.5, 0]
    B[10] = [0, 0.3 / 0.5, 0, -0.3 / 0.5]
    B[11] = [0.1 / 0.5, -0.1 / 0.5, 0.1 / 0.5, -0.1 / 0.5]
    return A, B


def rk4(x, u, dt=DT, substeps=100):
    A, B = np_AB()
    h = dt / substeps
    for _ in range(substeps):
        k1 = A @ x + B @ u
        k2 = A @ (x + 0.5 * h * k1) + B @ u
        k3 = A @ (x + 0.5 * h * k2) + B @ u
        k4 = A @ (x + h * k3) + B @ u
        x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


class Hover:
    """A nominal that commands hover (u = 0)."""

    def command(self, x, t=0.0, mu=1.0):
        return np.zeros(4)


class RecordingFilter:
    """Stands in for a SafetyFilter in run_episode: records (x, snapshot, path) and passes u_nom."""

    def __init__(self, max_obstacles=40):
        self.spec = types.SimpleNamespace(max_obstacles=max_obstacles,
                                          model=types.SimpleNamespace(position_indices=(0, 1)))
        self.policy_names = ("fake",)
        self.calls = []

    def step(self, x, snap, u_nom, plan=None, path=None):
        self.calls.append((np.array(x, float), snap, None if path is None else np.array(path)))
        return np.asarray(u_nom), types.SimpleNamespace(status=int(Status.OK), H=np.ones(1), selected=0)


# ---------------------------------------------------------------- sensing
def _rows_set(a):
    return sorted(tuple(np.round(r, 9)) for r in np.asarray(a))


def test_visible_obstacles_sensing_range():
    x = np.zeros(12)
    x[0:2] = (50.0, 50.0)
    dyn = [row(50.0 + 13.0 + 2.4 - 0.01, 50.0), row(50.0, 50.0 - 13.0 - 2.4 - 0.01), row(50.0 + 9.0, 50.0 + 9.0),
           row(50.0 - 10.5, 50.0 + 10.5, r=2.0), row(50.0 - 11.0, 50.0 + 11.0, r=2.0)]
    w = WarehouseWorld(dynamic=dyn)
    vis = w.visible_obstacles(x, 0.0)
    assert len(vis) == 16 + 3
    np.testing.assert_array_equal(vis[:16, 0:2], np.array(PILLARS))      # every pillar, always
    assert np.all(vis[:16, 6] == 7.0)
    # surfaces at 12.99 (in), 13.01 (out), 10.33 (in), 12.85 (in), 13.56 (out)
    assert _rows_set(vis[16:]) == _rows_set(np.array(dyn)[[0, 2, 3]])
    np.testing.assert_array_equal(w.sensed_mask(x, 0.0), [True, False, True, True, False])
    far = WarehouseWorld(dynamic=[row(95.0, 95.0)])
    assert len(far.visible_obstacles(x, 0.0)) == 16


def test_sensing_in_closed_loop_snapshots():
    """Every snapshot the filter receives holds the 16 pillars plus exactly the dynamic obstacles whose
    surface is within 13 m at that step (brute-force positions); the far ones never appear."""
    dyn = np.array([row(60.0, 95.0, 3.0, 0.0, r=2.41),      # far away (bounces at 98): never sensed
                    row(10.0, 25.45, r=2.42),               # surface 13.05 m from the start; the robot flies away
                    row(45.0, 10.0, -1.0, 0.0, r=2.43),     # comes into range as the robot nears (30, 10)
                    row(10.0, 22.0, 0.0, 0.8, r=2.44),      # in range at the start, then left behind
                    row(97.9, 50.0, 1.0, 0.3, r=2.45)])     # bouncing at the wall, far away
    steps = 180
    world = WarehouseWorld(dynamic=dyn)
    filt = RecordingFilter()
    ep = run_episode(world, WaypointPlanner(), filt, steps=steps)
    assert ep.failure is None and len(filt.calls) == steps
    truth = brute_propagate(dyn, steps)
    seen = {r: [] for r in dyn[:, 6]}
    for k, (x, snap, path) in enumerate(filt.calls):
        np.testing.assert_array_equal(x, ep.states[k])
        obs = snap.obstacles[snap.obstacle_mask]
        assert _rows_set(obs[obs[:, 6] == 7.0]) == _rows_set(world.static)
        d = np.hypot(truth[k][:, 0] - x[0], truth[k][:, 1] - x[1]) - truth[k][:, 6]
        expect = truth[k][d <= 13.0]
        got = obs[obs[:, 6] != 7.0]
        assert _rows_set(got) == _rows_set(expect), k
        for r in dyn[:, 6]:
            seen[r].append(bool(np.any(got[:, 6] == r)))
        assert path is not None and len(path) >= 2
    assert not any(seen[2.41]) and not any(seen[2.42]) and not any(seen[2.45])
    assert not seen[2.43][0] and seen[2.43][-1]              # entered the range
    assert seen[2.44][0] and not seen[2.44][-1]              # left it


# ---------------------------------------------------------------- sampling
def reference_sampler(rng, count=45, radius=2.4, attempts=2000):
    """quadrotor.md section 4, written from the text: x, y ~ U(3, 97) per attempt, rejection rules,
    then speed, mode, and the mode's draws in the order given."""
    placed = []
    for _ in range(count):
        for _ in range(attempts):
            x = rng.uniform(3.0, 97.0)
            y = rng.uniform(3.0, 97.0)
            if x <= 18.0 and y <= 18.0:
                continue
            if math.hypot(x - 10.0, y - 10.0) < 8.0:
                continue
            if any(math.hypot(x - cx, y - cy) < 7.0 + radius + 0.2 for cx, cy in PILLARS):
                continue
            if any(math.hypot(x - o[0], y - o[1]) < 2 * radius + 0.2 for o in placed):
                continue
            s = rng.uniform(3.0, 4.5)
            mode = rng.uniform(0.0, 1.0)
            if mode < 0.45:
                vx = s if rng.uniform(0.0, 1.0) < 0.5 else -s
                vy = rng.uniform(-0.25, 0.25)
            elif mode < 0.90:
                vx = rng.uniform(-0.25, 0.25)
                vy = s if rng.uniform(0.0, 1.0) < 0.5 else -s
            else:
                heading = rng.uniform(0.0, 2 * math.pi)
                vx, vy = s * math.cos(heading), s * math.sin(heading)
            placed.append(row(x, y, vx, vy, radius))
            break
    return np.array(placed)


@pytest.mark.parametrize("seed", [(0, 0), (11, 3), (5, 42)])
def test_sampling_matches_reference_sampler(seed):
    ours = WarehouseWorld.sampled(np.random.default_rng(list(seed))).dynamic
    ref = reference_sampler(np.random.default_rng(list(seed)))
    assert ours.shape == ref.shape == (45, 7)
    np.testing.assert_allclose(ours, ref, rtol=0, atol=1e-12)


def test_sampling_rules_and_statistics():
    n_worlds = 200
    obs = []
    for trial in range(n_worlds):
        o = sample_dynamic_obstacles(np.random.default_rng([3, trial]))
        assert o.shape == (45, 7)
        # rejection rules
        assert np.all((o[:, 0] >= 3) & (o[:, 0] <= 97) & (o[:, 1] >= 3) & (o[:, 1] <= 97))
        assert not np.any((o[:, 0] <= 18) & (o[:, 1] <= 18))
        assert np.all(np.hypot(o[:, 0] - 10, o[:, 1] - 10) >= 8.0)
        for cx, cy in PILLARS:
            assert np.all(np.hypot(o[:, 0] - cx, o[:, 1] - cy) >= 9.6)
        dd = np.hypot(o[:, None, 0] - o[None, :, 0], o[:, None, 1] - o[None, :, 1])
        assert np.all(dd[np.triu_indices(45, 1)] >= 5.0)
        assert np.all(o[:, 6] == 2.4) and np.all(o[:, [2, 5]] == 0)
        obs.append(o)
    o = np.concatenate(obs)
    N = len(o)
    vx, vy = o[:, 3], o[:, 4]
    speed = np.hypot(vx, vy)
    assert np.all(speed >= 3.0) and np.all(speed <= math.hypot(4.5, 0.25))
    x_like = (np.abs(vy) <= 0.25) & (np.abs(vx) >= 3.0)
    y_like = (np.abs(vx) <= 0.25) & (np.abs(vy) >= 3.0)
    other = ~(x_like | y_like)
    assert not np.any(x_like & y_like)
    assert np.all(np.abs(vx[x_like]) <= 4.5) and np.all(np.abs(vy[y_like]) <= 4.5)
    assert np.all(speed[other] <= 4.5 + 1e-12)                  # free headings have |v| = s exactly
    # the free mode (10 %) also lands in an axis band with probability q (Monte Carlo, independent stream)
    rng = np.random.default_rng(123)
    s, h = rng.uniform(3.0, 4.5, 1_000_000), rng.uniform(0, 2 * np.pi, 1_000_000)
    q = np.mean((np.abs(s * np.sin(h)) <= 0.25) & (np.abs(s * np.cos(h)) >= 3.0))
    for frac, p in ((x_like.mean(), 0.45 + 0.10 * q), (y_like.mean(), 0.45 + 0.10 * q),
                    (other.mean(), 0.10 * (1 - 2 * q))):
        assert abs(frac - p) < 4.0 * math.sqrt(p * (1 - p) / N) + 1e-3, (frac, p)
    for frac in ((vx[x_like] > 0).mean(), (vy[y_like] > 0).mean()):
        assert abs(frac - 0.5) < 4.0 * math.sqrt(0.25 / (N * 0.45))
    # the drift of the axis modes is U(-0.25, 0.25): mean ~ 0, spread 0.5 / sqrt(12)
    assert abs(np.std(vy[x_like]) - 0.5 / math.sqrt(12)) < 0.01
    # speed of the free mode ~ U(3, 4.5)
    assert abs(np.mean(speed[other]) - 3.75) < 4 * (1.5 / math.sqrt(12)) / math.sqrt(other.sum())


def test_sampling_is_seeded():
    a = WarehouseWorld.sampled(np.random.default_rng([0, 4])).dynamic
    b = WarehouseWorld.sampled(np.random.default_rng([0, 4])).dynamic
    c = WarehouseWorld.sampled(np.random.default_rng([0, 5])).dynamic
    assert np.array_equal(a, b) and not np.array_equal(a, c)


# ---------------------------------------------------------------- motion, bounce
def test_propagate_bounce_step_by_step():
    rng = np.random.default_rng(7)
    dyn = np.array([row(2.1, 50.0, -4.0, 0.1), row(97.95, 97.9, 4.5, 4.2), row(50.0, 2.02, 0.2, -3.3),
                    row(30.0, 60.0, 1.0, -1.0)]
                   + [row(*rng.uniform(3, 97, 2), *rng.uniform(-4.5, 4.5, 2)) for _ in range(6)])
    steps = 400
    out = propagate(dyn, steps, DT)
    truth = brute_propagate(dyn, steps)
    assert out.shape == (steps + 1, len(dyn), 7)
    for k in range(steps + 1):
        np.testing.assert_allclose(out[k], truth[k], rtol=0, atol=1e-9)
    # the first rows by hand: x 2.1 -> 1.9 (below 2: vx flips, position kept) -> 2.1
    np.testing.assert_allclose(out[1, 0, [0, 3]], [1.9, 4.0], atol=1e-12)
    np.testing.assert_allclose(out[2, 0, [0, 3]], [2.1, 4.0], atol=1e-12)
    np.testing.assert_allclose(out[1, 1, [0, 1, 3, 4]], [98.175, 98.11, -4.5, -4.2], atol=1e-12)
    np.testing.assert_allclose(out[1, 3, [3, 4]], [1.0, -1.0])       # inside: no flip
    # all bounce-free coordinates stay inside the padded walls
    assert np.all(out[:, :, 0:2] > 2.0 - 4.5 * DT) and np.all(out[:, :, 0:2] < 98.0 + 4.5 * DT)


def test_world_obstacles_over_time_and_beyond_the_episode():
    dyn = np.array([row(2.1, 50.0, -4.0, 0.1), row(60.0, 40.0, 3.0, 3.9)])
    w = WarehouseWorld(dynamic=dyn)
    truth = brute_propagate(dyn, 1000)
    for k in (0, 1, 17, 350, 351, 700, 1000):
        np.testing.assert_allclose(w.dynamic_at(k * DT), truth[k], rtol=0, atol=1e-9)
        obs = w.obstacles_at(k * DT)
        assert len(obs) == 18 and np.all(obs[:16, 6] == 7.0)


# ---------------------------------------------------------------- clearance, collisions, dynamics
def test_clearance_uses_true_radius():
    x = np.zeros(12)
    x[0:2] = (40.0, 60.0 + 7.0 + 1.0 + 0.05)              # 0.05 m from the pillar at (40, 60)
    w = WarehouseWorld()
    assert w.clearance(x) == pytest.approx(0.05, abs=1e-12)
    assert w.failure(x) is None
    x[1] = 60.0 + 8.0 - 0.05
    assert w.clearance(x) == pytest.approx(-0.05, abs=1e-12) and w.failure(x) == "collision"
    # a dynamic obstacle: distance 3.45 is clear (a 1.3 m margin would not be), 3.35 collides
    for gap, fail in ((3.45, None), (3.35, "collision")):
        x = np.zeros(12)
        x[0:2] = (30.0, 50.0)
        wd = WarehouseWorld(dynamic=[row(30.0 + gap, 50.0)])
        assert wd.clearance(x) == pytest.approx(gap - 3.4, abs=1e-12)
        assert wd.failure(x) == fail
    # brute force over all obstacles at a later time
    dyn = np.array([row(35.0, 50.0, -2.0, 0.0), row(10.0, 30.0, 0.0, 1.0)])
    wd = WarehouseWorld(dynamic=dyn)
    truth = brute_propagate(dyn, 40)[40]
    x = np.zeros(12)
    x[0:2] = (31.0, 49.0)
    allobs = np.concatenate([np.array([row(cx, cy, r=7.0) for cx, cy in PILLARS]), truth])
    ref = np.min(np.hypot(allobs[:, 0] - 31.0, allobs[:, 1] - 49.0) - allobs[:, 6] - 1.0)
    assert wd.clearance(x, 40 * DT) == pytest.approx(ref, abs=1e-9)


def test_episode_stops_at_first_collision():
    dyn = np.array([row(20.1, 10.0, -4.0, 0.0)])
    world = WarehouseWorld(dynamic=dyn)
    ep = run_episode(world, Hover(), None, steps=100)
    truth = brute_propagate(dyn, 100)
    pillar = min(math.hypot(10.0 - cx, 10.0 - cy) for cx, cy in PILLARS) - 7.0 - 1.0      # 6.14 m
    gaps = [min(math.hypot(10.0 - truth[k][0, 0], 10.0 - truth[k][0, 1]) - 3.4, pillar) for k in range(101)]
    first = next(k for k in range(101) if gaps[k] < 0)
    assert first == 34
    assert ep.failure == "collision" and ep.collided and len(ep.u) == first
    np.testing.assert_allclose(ep.clearance, gaps[:first + 1], rtol=0, atol=1e-9)
    assert np.all(ep.states[:, 0:2] == 10.0)                 # hovering in place


def test_world_step_is_exact_zoh_with_clipping():
    rng = np.random.default_rng(8)
    w = WarehouseWorld()
    for u in ([15.0, -20.0, 3.0, 0.0], rng.uniform(-9, 9, 4)):
        x = rng.normal(size=12)
        np.testing.assert_allclose(w.step(x, u), rk4(x, np.clip(u, -10, 10)), rtol=1e-11, atol=1e-11)
    x0 = w.x0
    assert x0[0] == 10.0 and x0[1] == 10.0 and np.all(x0[2:] == 0)
    np.testing.assert_array_equal(w.waypoints, WAYPOINTS)


def test_planner_switching():
    pl = WaypointPlanner()
    assert pl.wp_idx == 1
    np.testing.assert_array_equal(pl.path, WAYPOINTS[:2])
    x = np.zeros(12)
    x[0:2] = (29.5, 10.2)                                    # within 1 m of W[1]: advance once
    pl.command(x)
    assert pl.wp_idx == 2
    np.testing.assert_array_equal(pl.path, WAYPOINTS[:3])
    x[0:2] = (31.5, 12.0)                                    # not within 1 m of W[2], not passed
    pl.command(x)
    assert pl.wp_idx == 2
    # switch, then the new target is already passed: two increments in one call
    pl = WaypointPlanner(waypoints=[(0, 0), (10, 0), (10.5, 0), (30, 0)])
    x[0:2] = (10.8, 0.0)
    pl.command(x)
    assert pl.wp_idx == 3
    pl.command(x)
    assert pl.wp_idx == 3                                    # the last waypoint: never beyond
    # passed without coming within 1 m: one increment
    pl = WaypointPlanner()
    x[0:2] = (31.5, 13.0)
    pl.command(x)
    assert pl.wp_idx == 2


# ---------------------------------------------------------------- closed loops (paper Table II)
@pytest.fixture(scope="module")
def retrace_filter():
    return load_filter(CFG, overrides={"library_file": "quadrotor_retrace_library.yaml"})


@pytest.fixture(scope="module")
def plcbf16():
    return load_filter(CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 16, "rollout_output": "states"})


def np_heading_input(x, heading, speed=3.0, kp_v=7.0):
    """quadrotor.md section 2: a_xy = kp_v (v_des - v) saturated at 8, the attitude loop, the explicit
    inverse wrench map (not clipped)."""
    a = kp_v * (speed * np.array([math.cos(heading), math.sin(heading)]) - x[3:5])
    a = a * min(1.0, 8.0 / np.linalg.norm(a))
    F = 3.0 * (4.0 * (0.0 - x[2]) - 3.0 * x[5])
    ty = 0.5 * (10.0 * (a[0] / 9.8 - x[7]) - 4.0 * x[10])
    tx = 0.5 * (10.0 * (-a[1] / 9.8 - x[6]) - 4.0 * x[9])
    tz = 0.5 * (10.0 * (0.0 - x[8]) - 4.0 * x[11])
    return np.array([F / 4 + tx / 0.6 + tz / 0.4, F / 4 + ty / 0.6 - tz / 0.4,
                     F / 4 - tx / 0.6 + tz / 0.4, F / 4 - ty / 0.6 - tz / 0.4])


def test_shipped_library_rollouts_clip_to_the_box(plcbf16):
    """The shipped library (library_count 16, memoryless): the heading rollouts from a tilted, spinning
    state equal a NumPy closed loop with the motor forces clipped to [-10, 10] (the box is active)."""
    x0 = np.zeros(12)
    x0[[0, 1, 3, 4, 6, 7, 8, 9, 10, 11]] = [45.0, 30.0, 1.0, -2.0, 0.2, -0.3, 0.1, 2.0, -1.5, 0.4]
    _, info = plcbf16.step(x0, plcbf16.empty_snapshot(), np.zeros(4), None, WAYPOINTS[:4])
    clipped_any = False
    for i in range(16):
        h = 2 * math.pi * i / 16
        x, xs = x0.copy(), [x0.copy()]
        for _ in range(plcbf16.spec.horizon_steps):
            u = np_heading_input(x, h)
            clipped_any |= bool(np.any(np.abs(u) > 10.0))
            x = rk4(x, np.clip(u, -10.0, 10.0), substeps=4)
            xs.append(x)
        np.testing.assert_allclose(info.rollouts[i], np.array(xs), rtol=1e-9, atol=1e-9)
        np.testing.assert_allclose(info.u_policy[i], np.clip(np_heading_input(x0, h), -10, 10), atol=1e-10)
    assert clipped_any


# (seed, trial, steps): the retrace-only filter collides within `steps` steps (found in the Table II trials
# of seed 0, 350-step episodes), the 16-heading library does not collide and stays certified
CASES = [(0, 7, 40), (0, 90, 36)]


@pytest.mark.parametrize("seed,trial,steps", CASES, ids=[f"{s}-{t}" for s, t, _ in CASES])
def test_retrace_fails_where_16_headings_do_not(retrace_filter, plcbf16, seed, trial, steps):
    assert retrace_filter.policy_names == ("retrace",) and len(plcbf16.policy_names) == 17
    world = WarehouseWorld.sampled(np.random.default_rng([seed, trial]))
    ep_r = run_episode(world, WaypointPlanner(), retrace_filter, steps=steps)
    assert ep_r.failure == "collision", ep_r.summary()
    H_r = ep_r.H.reshape(len(ep_r.u), -1)
    assert np.any(H_r[:, 0] <= 0) and np.any(ep_r.status != int(Status.OK))      # it lost the certificate
    ep = run_episode(world, WaypointPlanner(), plcbf16, steps=steps)
    assert ep.failure is None and not ep.collided and len(ep.u) == steps, ep.summary()
    assert np.min(ep.clearance) > 0.5
    H = ep.H.reshape(steps, -1)
    # certified at every step; where the CBF-QP had no solution in the box the certified policy's own
    # control was applied (Alg. 1's defined fallback, status QP_INFEASIBLE), at most a few steps
    assert np.all(np.any(H > 0, axis=1))
    assert np.all(np.isin(ep.status, [int(Status.OK), int(Status.QP_INFEASIBLE)]))
    assert np.sum(ep.status != int(Status.OK)) <= 5
    assert np.all(np.abs(ep.u) <= 10.0)
    # the world check of the recorded states, independently of the episode's own clearance
    truth = brute_propagate(world.dynamic, steps)
    for k in range(1, steps + 1):
        p = ep.states[k, 0:2]
        obs = np.concatenate([world.static, truth[k]])
        assert np.min(np.hypot(obs[:, 0] - p[0], obs[:, 1] - p[1]) - obs[:, 6]) > 1.0
