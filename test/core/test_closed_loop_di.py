"""Closed loop (paper Sec. VI-A): go-to-goal nominal through a disk obstacle, with and without PL-CBF."""
import numpy as np
import pytest

from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

STEPS = 800


def true_clearance(world, states):
    """Independent clearance with the world's true robot radius (0.5 m) at every recorded state."""
    out = []
    for k, x in enumerate(states):
        obs = np.asarray(world.obstacles, float).reshape(-1, 7)
        centres = obs[:, 0:2] + k * world.dt * obs[:, 3:5]
        out.append(np.min(np.linalg.norm(centres - x[0:2], axis=1) - obs[:, 6] - 0.5))
    return np.array(out)


def test_nominal_alone_collides():
    world = DoubleIntegratorWorld()
    ep = run_episode(world, GoToGoalPlanner(), None, steps=STEPS)
    assert ep.collided
    assert np.min(true_clearance(world, ep.states)) < 0


@pytest.fixture(params=["continuous", "sampled"])
def closed_loop_filter(request, di_filter, di_shipped):
    return di_filter if request.param == "continuous" else di_shipped


def test_filter_static_obstacle(closed_loop_filter):
    di_filter = closed_loop_filter
    world = DoubleIntegratorWorld()
    assert world.robot_radius == 0.5
    ep = run_episode(world, GoToGoalPlanner(), di_filter, steps=STEPS)
    assert len(ep.u) == STEPS and ep.states.shape == (STEPS + 1, 4)
    assert not ep.collided
    clearance = true_clearance(world, ep.states)
    np.testing.assert_allclose(clearance, ep.clearance, atol=1e-12)
    assert np.all(clearance >= 0.0), float(clearance.min())
    assert np.any(ep.intervention > 1e-6)                         # the filter had to act
    assert np.all(np.abs(ep.u) <= 0.5 + 1e-12)                    # commands inside the box
    assert np.max(ep.states[:, 0]) > 2.0                          # got past the obstacle
    assert world.goal_reached(ep.states[-1]), ep.states[-1]       # and reached the goal


def test_filter_moving_obstacle_crossing(closed_loop_filter):
    """Needs the explicit time derivative dH/dt of moving obstacles in the CBF constraint
    (without it the robot collided at step ~161 with clearance -0.0047 m)."""
    world = DoubleIntegratorWorld(obstacles=np.array([[2.0, -6.0, 0.0, 0.0, 0.6, 0.0, 1.0]]))
    nominal = run_episode(world, GoToGoalPlanner(), None, steps=STEPS)
    assert nominal.collided                                       # the crossing obstacle does hit the nominal
    ep = run_episode(world, GoToGoalPlanner(), closed_loop_filter, steps=STEPS)
    clearance = true_clearance(world, ep.states)
    assert not ep.collided and np.all(clearance >= 0.0), (len(ep.u), float(clearance.min()))


def test_sampled_condition_keeps_every_step_certified(di_shipped):
    """With the shipped sampled condition the static-obstacle episode never loses the certificate
    and the CBF-QP is always feasible (the continuous condition had 108 fallback steps here)."""
    world = DoubleIntegratorWorld()
    ep = run_episode(world, GoToGoalPlanner(), di_shipped, steps=STEPS)
    assert np.all(ep.status == 0), np.unique(ep.status, return_counts=True)
    assert np.all(np.max(ep.H, axis=1) > 0)
    assert world.goal_reached(ep.states[-1])
