"""Obstacles that bounce off known walls (obstacle_box) and positions-only rollout output."""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.core import constraints
from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.snapshot import make_snapshot

CFG = Path(__file__).resolve().parents[2] / "test" / "data" / "quadrotor_reference_setup.yaml"   # one 2.3 m inflation
BOX = (2.0, 98.0, 2.0, 98.0)
R_ROBOT = 2.3


def np_h(p, t, obstacles, box):
    """min_j ||p - c_j(t)|| - r_j - R with c = c0 + v t mirrored once at each wall (written from the doc)."""
    vals = []
    for row in obstacles:
        c = row[0:2] + t * row[3:5]
        for j, (lo, hi) in enumerate(((box[0], box[1]), (box[2], box[3]))):
            if c[j] < lo:
                c[j] = 2 * lo - c[j]
            elif c[j] > hi:
                c[j] = 2 * hi - c[j]
        vals.append(np.hypot(*(p - c)) - row[6] - R_ROBOT)
    return min(vals)


@pytest.fixture(scope="module")
def setup():
    rng = np.random.default_rng(4)
    obs = np.zeros((6, 7))
    obs[:, 0] = rng.uniform(2.5, 10.0, 6)          # near the lower-left walls: reflections within a few s
    obs[:, 1] = rng.uniform(2.5, 10.0, 6)
    obs[:, 3:5] = rng.uniform(-4.5, 4.5, (6, 2))
    obs[:, 6] = 2.4
    snap = make_snapshot(obs, max_obstacles=8)
    cp = constraints.make_constraint_params(12, R_ROBOT, obstacle_box=BOX)
    return obs, snap, cp


def test_h_mirrors_the_prediction_at_the_walls(setup):
    obs, snap, cp = setup
    rng = np.random.default_rng(5)
    reflected = 0
    for _ in range(200):
        x = np.zeros(12)
        x[0:2] = rng.uniform(0.0, 14.0, 2)
        t = rng.uniform(0.0, 4.0)
        got = float(constraints.h(jnp.asarray(x), t, snap, cp, (0, 1)))
        assert abs(got - np_h(x[0:2], t, obs, BOX)) < 1e-12
        c = obs[:, 0:2] + t * obs[:, 3:5]
        reflected += int(np.any(c < 2.0))
    assert reflected > 50          # the walls were actually in play


def test_time_derivative_with_reflection_matches_finite_differences(setup):
    obs, snap, cp = setup
    rng = np.random.default_rng(6)
    for _ in range(40):
        x = np.zeros(12)
        x[0:2] = rng.uniform(0.0, 14.0, 2)
        t = rng.uniform(0.1, 3.9)
        dx = np.zeros(12)
        dx[0:2] = rng.normal(size=2)
        _, tangent = jax.jvp(lambda xx, tt: constraints.h(xx, tt, snap, cp, (0, 1)), (jnp.asarray(x), jnp.asarray(t)),
                             (jnp.asarray(dx), jnp.asarray(1.0)))
        eps = 1e-6
        fd = (np_h(x[0:2] + eps * dx[0:2], t + eps, obs, BOX) - np_h(x[0:2] - eps * dx[0:2], t - eps, obs, BOX)) / (2 * eps)
        assert abs(float(tangent) - fd) < 1e-5


def test_without_box_the_prediction_is_constant_velocity(setup):
    obs, snap, _ = setup
    cp = constraints.make_constraint_params(12, R_ROBOT)
    assert cp.obstacle_box is None
    x = np.zeros(12)
    x[0:2] = (1.0, 1.0)
    t = 3.0
    c = obs[:, 0:2] + t * obs[:, 3:5]
    ref = np.min(np.hypot(*(x[0:2] - c).T) - 2.4 - R_ROBOT)
    assert abs(float(constraints.h(jnp.asarray(x), t, snap, cp, (0, 1))) - ref) < 1e-12


@pytest.mark.parametrize("box", [[2.0, 98.0, 2.0], [98.0, 2.0, 2.0, 98.0], [2.0, 98.0, "a", 98.0]])
def test_bad_obstacle_box_names_the_key(box):
    with pytest.raises((ConfigError, ValueError), match="obstacle_box"):
        load_filter(CFG, overrides={"obstacle_box": box, "library_file": "quadrotor_library.yaml", "library_count": 2})


def test_positions_only_rollouts_are_the_positions_of_the_states():
    from plcbf_ros.scenarios.quadrotor import WarehouseWorld, WaypointPlanner

    pos = load_filter(CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4})
    full = load_filter(CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4, "rollout_output": "states"})
    world = WarehouseWorld.sampled(np.random.default_rng([0, 2]))
    planner = WaypointPlanner()
    x = world.x0.copy()
    x[3] = 2.0
    u = planner.command(x)
    snap = make_snapshot(world.visible_obstacles(x, 0.0), 1.0, pos.spec.max_obstacles, reference_position=x[0:2])
    _, ip = pos.step(x, snap, u, None, planner.path)
    _, i_full = full.step(x, snap, u, None, planner.path)
    assert np.asarray(ip.rollouts).shape == (5, 61, 2)
    assert np.asarray(i_full.rollouts).shape == (5, 61, 12)
    np.testing.assert_array_equal(np.asarray(ip.rollouts), np.asarray(i_full.rollouts)[:, :, 0:2])
    np.testing.assert_array_equal(pos.rollout_positions(ip), full.rollout_positions(i_full))
    with pytest.raises(ConfigError, match="rollout_output"):
        load_filter(CFG, overrides={"rollout_output": "velocities", "library_file": "quadrotor_library.yaml", "library_count": 2})
