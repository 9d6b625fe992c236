"""dH_T/dt of moving obstacles (the explicit time term of the CBF condition) against finite differences in
time, with the library itself computing H_T:

  * continuous condition: dH/dt = L_f H - grad H . f (gradient 'forward') against central differences of
    H_T over the snapshot clock, i.e. the obstacles moved by v s (double integrator and highway);
  * sampled condition: H_next(pi) = H + dt (L_f H + L_g H . pi) equals H_T one period later, from the
    rollout's next state with the obstacles advanced by v dt (double integrator);
  * closed loop: a crossing obstacle hits the double integrator when the term is removed (the method's
    gradient function wrapped to return dH/dt = 0; the library has no option for it) and is avoided with it.
"""
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.models import Env
from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

from highway_reference import finite_differences

REPO = Path(__file__).resolve().parents[2]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"
HIGHWAY_CONFIG = REPO / "config" / "highway.yaml"
CONTINUOUS = {"gradient": "forward", "cbf_condition": "continuous"}
CLOCK_STEP = 1e-4          # s: obstacles move by <= 6e-4 m; H's rounding (~1e-15) / 1e-4 is ~1e-11


def shifted(obstacles, s):
    """The obstacles as seen s seconds later: p_o + v_o s (constant velocity, as the filter predicts)."""
    out = np.array(obstacles, float).reshape(-1, 7)
    out[:, 0:3] += s * out[:, 3:6]
    return out


def clock_derivative(filt, x, obstacles, mu, u_nom, plan=None):
    """Finite differences of the library's H_T (P,) in the snapshot clock (highway_reference's
    finite_differences: Richardson central, one-sided ones, kinks)."""
    def H_at(S):                                              # S (P, B, 1) -> (P, B)
        cols = [filt.step(x, make_snapshot(shifted(obstacles, s), mu, filt.spec.max_obstacles), u_nom, plan)[1].H
                for s in S[0, :, 0]]
        return np.stack(cols, axis=1), np.zeros((len(filt.policy_names), S.shape[1]), int)
    return finite_differences(H_at, np.zeros((len(filt.policy_names), 1)), np.array([CLOCK_STEP]))


def check_time_derivative(filt, cases, drift):
    """dH/dt = L_f H - grad H . f of every policy against the clock differences; at a kink (the active
    obstacle or sample switches within 2 s) within the one-sided ones. Tolerance 1e-6 relative + 1e-11 (1 + |H|)
    / s (O(s^4) truncation, rounding). Returns (entries checked, entries with |dH/dt| > 1e-3)."""
    checked = moving = 0
    for x, obstacles, mu, u_nom in cases:
        _, info = filt.step(x, make_snapshot(obstacles, mu, filt.spec.max_obstacles), u_nom)
        dHdt = info.LfH - info.grad_H @ drift(x, mu)
        fd = clock_derivative(filt, x, obstacles, mu, u_nom)
        atol = 1e-6 * np.abs(fd.central) + 1e-11 * (1 + np.abs(info.H))[:, None] / CLOCK_STEP
        _, ok = fd.resolve(dHdt[:, None], atol)
        assert np.all(ok), (x, dHdt, fd.central[:, 0], fd.forward[:, 0], fd.backward[:, 0])
        checked += len(dHdt)
        moving += int(np.sum(np.abs(dHdt) > 1e-3))
    return checked, moving


# ---------------------------------------------------------------------------------------- double integrator
def di_drift(x, mu):
    return np.array([x[2], x[3], 0.0, 0.0])


def di_cases():
    """Approaches to a disk crossing the path (0.6 m/s along +y) beside a second one drifting along -x."""
    obstacles = np.array([[0.5, -2.5, 0.0, 0.0, 0.6, 0.0, 1.0], [4.0, 2.0, 0.0, -0.4, -0.1, 0.0, 0.8]])
    out = []
    for px in (-4.0, -2.5):
        for py in (-0.8, 0.0, 0.6):
            for vx, vy in ((1.0, 0.0), (0.6, 0.3), (1.4, -0.2)):
                out.append((np.array([px, py, vx, vy]), obstacles, 1.0, np.array([0.3, -0.1])))
    return out


def test_dhdt_matches_clock_differences_double_integrator(di_filter):
    """The continuous condition's dH/dt of the double integrator (config/double_integrator.yaml with
    gradient 'forward') against differences of H_T over the snapshot clock."""
    assert di_filter.spec.gradient == "forward" and di_filter.spec.cbf_condition == "continuous"
    checked, moving = check_time_derivative(di_filter, di_cases(), di_drift)
    assert moving >= checked // 4, (checked, moving)


def test_sampled_next_value_is_the_value_one_period_later(di_shipped):
    """The shipped (sampled) condition has no separate dH/dt: the held step advances the obstacles by dt.
    H_next(pi) = H + dt (L_f H + L_g H . pi) must equal H_T at the rollout's next state x_1 with the obstacles
    at v dt (every policy of the library is time invariant: stop, up, down and the held nominal)."""
    checked = 0
    for x, obstacles, mu, u_nom in di_cases():
        _, info = di_shipped.step(x, make_snapshot(obstacles, mu, 8), u_nom)
        predicted = info.H + di_shipped.spec.dt * (info.LfH + np.sum(info.LgH * info.u_policy, axis=1))
        for i in range(len(info.H)):
            x1 = info.rollouts[i, 1]
            _, later = di_shipped.step(x1, make_snapshot(shifted(obstacles, di_shipped.spec.dt), mu, 8), u_nom)
            assert predicted[i] == pytest.approx(later.H[i], abs=1e-9), (x, i, predicted[i], later.H[i])
            checked += 1
    assert checked == 4 * len(di_cases())


# ---------------------------------------------------------------------------------------- highway
@pytest.fixture(scope="module")
def highway_continuous():
    return load_filter(HIGHWAY_CONFIG, overrides=CONTINUOUS)


def highway_cases():
    """A slower car ahead in the lane, one merging across from the next lane, one crossing the road,
    dry and icy."""
    out = []
    for i, (px, py, V, mu) in enumerate(((50.0, 0.2, 12.0, 1.0), (55.0, -0.3, 10.0, 0.25), (48.0, 3.8, 13.0, 0.5),
                                        (60.0, 0.0, 9.0, 1.0), (52.0, -4.1, 11.0, 0.25), (45.0, 0.5, 14.0, 1.0))):
        x = np.array([px, py, 0.01 * (-1) ** i, 0.02, -0.01, V, 0.01, 300.0 * i])
        obstacles = np.array([[px + 18.0, py, 0.0, 4.0, 0.0, 0.0, 2.0],                  # slower car ahead
                              [px + 25.0, py + 4.0, 0.0, 2.0, -1.5, 0.0, 2.0],           # merging
                              [px + 30.0, -6.0, 0.0, 0.0, 3.0 + 0.5 * i, 0.0, 2.0]])     # crossing
        out.append((x, obstacles, mu, np.array([0.05, 200.0])))
    return out


def test_dhdt_matches_clock_differences_highway(highway_continuous):
    """The same on config/highway.yaml (continuous condition, gradient 'forward'), moving cars."""
    model = highway_continuous.spec.model
    checked, moving = check_time_derivative(highway_continuous, highway_cases(),
                                            lambda x, mu: np.asarray(model.f(x, Env(mu=np.asarray(mu)))))
    assert moving >= checked // 3, (checked, moving)


# ---------------------------------------------------------------------------------------- closed loop
CROSSING = np.array([[2.0, -6.0, 0.0, 0.0, 0.6, 0.0, 1.0]])    # crosses the robot's path at 0.6 m/s
STEPS = 260                                                     # past the closest approach (step ~175)


def without_time_term(monkeypatch):
    """A double-integrator filter (continuous, forward) whose CBF rows lack dH/dt: the method's gradient
    function (plcbf_ros.methods.pl_cbf.library_values_and_gradients, looked up when the step is traced)
    wrapped to return dH/dt = 0. The filter is new, so its step is traced with the wrapper."""
    import plcbf_ros.methods.pl_cbf as pl_cbf

    original = pl_cbf.library_values_and_gradients

    def zero_dhdt(*args, **kwargs):
        H, grad, dH_dt, xs, u0 = original(*args, **kwargs)
        return H, grad, 0.0 * dH_dt, xs, u0

    monkeypatch.setattr(pl_cbf, "library_values_and_gradients", zero_dhdt)
    return load_filter(DI_CONFIG, overrides=CONTINUOUS)


def clearance(world, states):
    """Independent clearance (true robot radius 0.5 m) of each recorded state to the moving disk."""
    t = np.arange(len(states)) * world.dt
    centres = CROSSING[0, 0:2] + t[:, None] * CROSSING[0, 3:5]
    return np.linalg.norm(states[:, 0:2] - centres, axis=1) - CROSSING[0, 6] - world.robot_radius


def test_crossing_obstacle_needs_the_time_term(di_filter, monkeypatch):
    """Closed loop through a crossing disk: with dH/dt the robot keeps clear; with the term removed it
    collides (measured: step ~161, clearance -0.005 m). The removed term really is zero in that filter and
    non-zero in the library's."""
    world = DoubleIntegratorWorld(obstacles=CROSSING)
    safe = run_episode(world, GoToGoalPlanner(), di_filter, steps=STEPS)
    assert len(safe.u) == STEPS and not safe.collided
    assert np.min(clearance(world, safe.states)) >= 0.0
    assert np.any(safe.intervention > 1e-6)

    broken = without_time_term(monkeypatch)
    x, snap = np.array([1.0, 0.5, 1.2, 0.0]), make_snapshot(CROSSING, 1.0, 8)
    _, info_b = broken.step(x, snap, np.zeros(2))
    _, info_f = di_filter.step(x, snap, np.zeros(2))
    f = di_drift(x, 1.0)
    np.testing.assert_allclose(info_b.LfH - info_b.grad_H @ f, 0.0, atol=1e-12)
    assert np.max(np.abs(info_f.LfH - info_f.grad_H @ f)) > 1e-2
    hit = run_episode(DoubleIntegratorWorld(obstacles=CROSSING), GoToGoalPlanner(), broken, steps=STEPS)
    assert hit.collided and np.min(clearance(world, hit.states)) < 0.0, np.min(clearance(world, hit.states))
