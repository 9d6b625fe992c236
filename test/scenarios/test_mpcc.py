"""MPCC nominal for the highway (plcbf_ros/scenarios/mpcc.py): closed-loop behaviour, no obstacles."""
import math
import time
import types

import numpy as np
import osqp
import pytest

from plcbf_ros.models.vehicle import VehicleParams
from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.highway import HighwayWorld
from plcbf_ros.scenarios.mpcc import MPCCPlanner

P = VehicleParams()
U_MAX = np.array([P.delta_rate_max, P.tau_rate_max])


def _world(py0=0.0, V0=10.0, mu=1.0):
    w = HighwayWorld(obstacles=np.zeros((0, 7)), mu_dry=mu, v0=V0)
    w.x0 = w.x0.copy()
    w.x0[1] = py0
    return w


def _closed_loop(planner, world, steps):
    """States (steps + 1, 8), commands (steps, 2), plans (steps, H, 2), statuses, (steps, 2) of the planner's
    solve_ms and the wall time of its command() call, in ms."""
    x = np.array(world.x0, float)
    xs, us, plans, stats, ms = [x], [], [], [], []
    for k in range(steps):
        t0 = time.perf_counter()
        u = planner.command(x, k * world.dt, world.friction(x))
        call_ms = (time.perf_counter() - t0) * 1e3
        us.append(np.array(u)); plans.append(np.array(planner.plan)); stats.append(planner.last_status)
        ms.append((planner.solve_ms, call_ms))
        x = world.step(x, u)
        xs.append(x)
    return np.array(xs), np.array(us), np.array(plans), stats, np.array(ms)


@pytest.fixture(scope="module")
def planner():
    return MPCCPlanner()


@pytest.fixture(scope="module")
def off_centre(planner):
    """280 steps (14 s, one highway episode) from py = 1.0 m on dry asphalt."""
    planner.reset()
    return _closed_loop(planner, _world(py0=1.0), 280)


def test_converges_to_centre_lane_and_v_ref(off_centre, planner):
    xs, _, _, stats, _ = off_centre
    k6 = int(round(6.0 / 0.05))
    assert np.all(np.abs(xs[k6:, 1]) < 0.2), np.abs(xs[k6:, 1]).max()
    assert np.all(np.abs(xs[k6:, 5] - planner.v_ref) < 0.5), xs[k6:, 5]
    assert all(not s.startswith("fallback") for s in stats), [s for s in stats if s.startswith("fallback")][:3]


def test_inputs_in_box_and_plan_consistent(off_centre, planner):
    _, us, plans, _, _ = off_centre
    assert plans.shape[1:] == (planner.horizon, 2) == (30, 2)
    assert np.all(np.isfinite(us))
    assert np.all(np.abs(us) <= U_MAX + 1e-9)
    assert np.all(np.abs(plans) <= U_MAX + 1e-9)
    np.testing.assert_array_equal(plans[:, 0, :], us)
    # It actually steers back (not a zero command that happens to satisfy the box).
    assert np.min(us[:20, 0]) < -0.05


def test_solve_time_is_reported(off_centre):
    """Every call reports its own time in ms: within that call's wall time (the speed itself is measured
    by bench/mpcc_step.py)."""
    solve_ms, call_ms = off_centre[4].T
    assert np.all(solve_ms > 0.0) and np.all(solve_ms <= call_ms), np.max(solve_ms - call_ms)
    assert len(set(solve_ms.tolist())) > len(solve_ms) // 2          # measured per call, not a stale value


def test_accelerates_from_5_to_v_ref(planner):
    planner.reset()
    xs, _, _, _, _ = _closed_loop(planner, _world(V0=5.0), 120)
    assert xs[20, 5] > 6.0                        # accelerating after 1 s
    assert np.all(np.abs(xs[-20:, 5] - planner.v_ref) < 0.5), xs[-20:, 5]
    assert np.all(np.abs(xs[:, 1]) < 0.2)


def test_stable_on_ice_with_ice_model(planner):
    planner.reset()
    world = _world(py0=0.5, mu=0.25)
    xs, _, _, stats, _ = _closed_loop(planner, world, 160)
    assert world.friction(xs[0]) == 0.25
    assert np.all(np.abs(xs[:, 4]) < math.radians(10.0)), np.degrees(np.abs(xs[:, 4]).max())
    assert np.all(np.abs(xs[:, 3]) < 0.5)
    assert all(world.failure(x) is None for x in xs)
    assert abs(xs[-1, 1]) < 0.2 and abs(xs[-1, 5] - planner.v_ref) < 0.5
    assert all(not s.startswith("fallback") for s in stats)


def test_tracks_the_lane_it_is_in(planner):
    """From py = 3.6 m the nearest centre line is y = +4 (left lane), not the road centre."""
    planner.reset()
    world = _world(py0=3.6)
    ep = run_episode(world, planner, steps=120)
    py = ep.states[:, 1]
    assert np.all(py > 3.0)
    assert np.all(np.abs(py[-40:] - 4.0) < 0.2), py[-40:]


def _fail_then_recover(planner, monkeypatch, fake_solve):
    planner.reset()
    x = np.array([5.0, 0.8, 0.02, 0.0, 0.0, 9.0, 0.01, 100.0])
    planner.command(x, 0.0, 1.0)                  # builds the persistent OSQP object
    assert not planner.last_status.startswith("fallback")
    solver = planner._solver
    monkeypatch.setattr(solver, "solve", fake_solve)
    u = planner.command(x, 0.05, 1.0)
    assert planner.last_status.startswith("fallback"), planner.last_status
    assert u.shape == (2,) and np.all(np.isfinite(u)) and np.all(np.abs(u) <= U_MAX + 1e-9)
    assert planner.plan.shape == (30, 2) and np.all(np.isfinite(planner.plan))
    np.testing.assert_array_equal(planner.plan[0], u)
    assert u[0] < 0.0                             # fallback steers back toward y = 0 (car is left of it)
    monkeypatch.undo()
    planner.command(x, 0.1, 1.0)                  # solver works again: no longer in fallback
    assert not planner.last_status.startswith("fallback"), planner.last_status
    assert planner._solver is solver


def test_fallback_when_osqp_raises(planner, monkeypatch):
    def boom(*a, **k):
        raise osqp.OSQPException("injected failure")
    _fail_then_recover(planner, monkeypatch, boom)


def test_fallback_when_osqp_returns_garbage(planner, monkeypatch):
    n = planner._nvar

    def garbage(*a, **k):
        info = types.SimpleNamespace(status_val=osqp.SolverStatus.OSQP_SOLVED, status="solved", iter=1)
        return types.SimpleNamespace(x=np.full(n, np.nan), y=None, info=info)
    _fail_then_recover(planner, monkeypatch, garbage)


def test_fallback_when_osqp_not_solved(planner, monkeypatch):
    n = planner._nvar

    def maxiter(*a, **k):
        info = types.SimpleNamespace(status_val=osqp.SolverStatus.OSQP_PRIMAL_INFEASIBLE,
                                     status="primal infeasible", iter=1)
        return types.SimpleNamespace(x=np.zeros(n), y=None, info=info)
    _fail_then_recover(planner, monkeypatch, maxiter)


def test_prediction_model_uses_mu(planner):
    """Turning hard at 12 m/s the front tire saturates on ice: the ice plan must differ from the dry one."""
    x = np.array([5.0, 1.0, 0.05, 0.3, 0.0, 12.0, 0.1, 0.0])
    plans = []
    for mu in (1.0, 0.25):
        planner.reset()
        planner.command(x, 0.0, mu)
        assert not planner.last_status.startswith("fallback")
        plans.append(planner.plan.copy())
    assert np.max(np.abs(plans[0][:, 0] - plans[1][:, 0])) > 0.05


@pytest.mark.parametrize("mu", [1.0, 0.25])
def test_prediction_matches_true_rollout(planner, mu):
    """The linearised prediction agrees with the true (RK4) vehicle driven by the plan (model, scaling, signs)."""
    world = _world(py0=0.5, V0=8.0, mu=mu)
    planner.reset()
    x = np.array(world.x0, float)
    for k in range(5):                             # a few RTI steps so the linearisation point is warm
        x = world.step(x, planner.command(x, k * world.dt, mu))
    planner.command(x, 0.25, mu)
    pred = planner.predicted
    assert pred.shape == (31, 8)
    np.testing.assert_allclose(pred[0], x, rtol=1e-3, atol=1e-3)   # up to the OSQP tolerance
    xr = x.copy()
    for j in range(planner.horizon):
        xr = world.step(xr, planner.plan[j])
        assert np.all(np.abs(xr[:2] - pred[j + 1, :2]) < 0.1), (j, xr, pred[j + 1])
        assert abs(xr[5] - pred[j + 1, 5]) < 0.1 and abs(xr[7] - pred[j + 1, 7]) < 50.0, (j, xr, pred[j + 1])
    assert pred[-1, 5] - pred[0, 5] > 1.0          # it plans to accelerate toward v_ref
