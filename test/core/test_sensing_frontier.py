"""The sensing frontier (sensing_range, unseen_obstacle_speed/radius/window): values against a hand-worked
case and NumPy, derivatives against finite differences, the window, and the configuration errors."""
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, build_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.precision import enable_x64

enable_x64()

R_S, V_U, R_U, R_ROB = 10.0, 1.5, 0.3, 0.5
DT, T = 0.1, 2.0


def cfg(**kw):
    base = dict(model="double_integrator", model_params={"a_max": 0.5},
                library=[{"name": "coast", "type": "constant_input", "params": {"u": [0.0, 0.0]}}],
                horizon=T, dt=DT, integrator="rk4", alpha=1.0, robot_radius=R_ROB, cbf_condition="continuous",
                gradient="forward", sensing_range=R_S, unseen_obstacle_speed=V_U, unseen_obstacle_radius=R_U)
    base.update(kw)
    return base


def np_H(x, obstacles=(), t0=0.0, origin=None, window=np.inf, horizon=T):
    """H_T of the coasting rollout p(t) = p0 + v0 t, written from the equations (docs/methods.md):
    min over samples k dt of the obstacle terms and, for k dt <= window, R_s - |p - o| - v_u (t0 + t) - r_u - r_rob."""
    p0, v0 = np.asarray(x[:2], float), np.asarray(x[2:], float)
    o = p0 if origin is None else np.asarray(origin, float)
    vals = []
    for k in range(int(round(horizon / DT)) + 1):
        t = k * DT
        p = p0 + v0 * t
        for ob in obstacles:
            vals.append(np.hypot(*(p - ob[:2])) - ob[6] - R_ROB)
        if t <= window + 1e-9:
            vals.append(R_S - np.hypot(*(p - o)) - V_U * (t0 + t) - R_U - R_ROB)
    return min(vals)


def test_hand_worked_frontier():
    """Robot at the origin moving at 2 m/s along x, nothing sensed: along the rollout p = (2t, 0) the
    frontier is 10 - 2t - 1.5t - 0.3 - 0.5 = 9.2 - 3.5t, smallest at t = T = 2 s: H = 2.2;
    with the window tau = 1 s: 9.2 - 3.5 = 5.7; off (sensing_range 0): no constraint at all."""
    snap = make_snapshot(None, 1.0, 4)
    _, info = build_filter(cfg()).step([0.0, 0.0, 2.0, 0.0], snap, [0.0, 0.0])
    assert info.H[0] == pytest.approx(2.2, abs=1e-12)
    # L_f H + dH/dt = d/dt (9.2 - 3.5 t): -3.5; L_g H = dH/dv = -T = -2 along x (the end point moves by T dv)
    assert info.LfH[0] == pytest.approx(-3.5, abs=1e-12)
    assert np.allclose(info.LgH[0], [-2.0, 0.0], atol=1e-12)
    _, info = build_filter(cfg(unseen_obstacle_window=1.0)).step([0.0, 0.0, 2.0, 0.0], snap, [0.0, 0.0])
    assert info.H[0] == pytest.approx(5.7, abs=1e-12)
    _, info = build_filter(cfg(sensing_range=0.0)).step([0.0, 0.0, 2.0, 0.0], snap, [0.0, 0.0])
    assert info.H[0] > 1e5                      # no constraint: the 'no constraint' value
    # a sensed obstacle nearer than the frontier is the active term again
    obs = np.array([[3.0, 1.2, 0, 0, 0, 0, 0.5]])
    _, info = build_filter(cfg()).step([0.0, 0.0, 2.0, 0.0], make_snapshot(obs, 1.0, 4), [0.0, 0.0])
    assert info.H[0] == pytest.approx(1.2 - 0.5 - R_ROB, abs=1e-12)


LAYOUTS = ["rows", "vmap", "reverse", "forward"]


@pytest.mark.parametrize("layout", LAYOUTS)
def test_sampled_condition_one_period_later(layout):
    """cbf_condition sampled: H_next is the frontier one held period later from the same origin:
    9.2 - 3.5 (T + dt) = 1.85 at the last sample, so L_f H = (1.85 - 2.2) / dt = -3.5 exactly (every
    tangent layout)."""
    f = build_filter(cfg(cbf_condition="sampled", gradient="lie", tangent_layout=layout))
    _, info = f.step([0.0, 0.0, 2.0, 0.0], make_snapshot(None, 1.0, 4), [0.0, 0.0])
    assert info.H[0] == pytest.approx(2.2, abs=1e-12)
    assert info.LfH[0] == pytest.approx(-3.5, abs=1e-9)
    # the held input moves the last sample by u (dt^2 / 2 + dt T): dH_next/du / dt = -(0.005 + 0.2) / 0.1
    assert np.allclose(info.LgH[0], [-2.05, 0.0], atol=1e-9)


@pytest.mark.parametrize("window", [0.0, 1.3])
def test_values_and_gradient_against_numpy(window):
    """Random states with obstacles: H against np_H, grad_x H and dH/dt against central differences of np_H
    with the origin held (the snapshot's position does not move with the state)."""
    rng = np.random.default_rng(7)
    f = build_filter(cfg(unseen_obstacle_window=window))
    w = np.inf if window == 0 else window
    checked_frontier = 0
    for _ in range(12):
        x = np.concatenate([rng.uniform(-1, 1, 2), rng.uniform(-2.5, 2.5, 2)])
        obs = np.zeros((2, 7))
        obs[:, :2] = rng.uniform(-8, 8, (2, 2))
        obs[:, 6] = 0.6
        _, info = f.step(x, make_snapshot(obs, 1.0, 4), [0.0, 0.0])
        H = np_H(x, obs, window=w)
        assert info.H[0] == pytest.approx(H, abs=1e-10)
        eps = 1e-6
        fd = np.array([(np_H(x + eps * e, obs, origin=x[:2], window=w) - np_H(x - eps * e, obs, origin=x[:2], window=w))
                       / (2 * eps) for e in np.eye(4)])
        fd_t = (np_H(x, obs, t0=eps, window=w) - np_H(x, obs, t0=-eps, window=w)) / (2 * eps)
        assert np.allclose(info.grad_H[0], fd, atol=1e-5), (info.grad_H[0], fd)
        assert info.LfH[0] == pytest.approx(fd[:2] @ x[2:] + fd_t, abs=1e-5)
        checked_frontier += fd_t != 0.0
    assert checked_frontier >= 3           # the frontier was the active term in several draws


@pytest.mark.parametrize("layout", LAYOUTS)
def test_window_follows_the_rollout_not_the_clock(layout):
    """sampled: the window covers the first tau of the rollout from x_1 too (samples 1 .. tau/dt + 1), so
    H_next is the frontier at t = tau + dt: 9.2 - 3.5 * 1.1 = 5.35 -> L_f H = (5.35 - 5.7) / dt, and
    dH_next/du = -(dt^2 / 2 + dt tau) along x."""
    f = build_filter(cfg(cbf_condition="sampled", gradient="lie", unseen_obstacle_window=1.0, tangent_layout=layout))
    _, info = f.step([0.0, 0.0, 2.0, 0.0], make_snapshot(None, 1.0, 4), [0.0, 0.0])
    assert info.H[0] == pytest.approx(5.7, abs=1e-12)
    assert info.LfH[0] == pytest.approx(-3.5, abs=1e-9)
    assert np.allclose(info.LgH[0], [-(0.005 + 0.1) / DT, 0.0], atol=1e-9)


@pytest.mark.parametrize("method,extra", [("mps", {"backup_policy": "coast"}),
                                          ("backup_cbf", {"backup_policy": "coast"})])
def test_single_fallback_methods_see_the_frontier(method, extra):
    """The baselines evaluate the same constraint: the coasting backup at 4 m/s along x leaves the
    frontier (9.2 - 5.5 t < 0 for t > 1.67 s) so its H is 9.2 - 5.5 * 2 = -1.8."""
    f = build_filter(cfg(method=method, **extra))
    _, info = f.step([0.0, 0.0, 4.0, 0.0], make_snapshot(None, 1.0, 4), [0.0, 0.0])
    assert info.H[0] == pytest.approx(-1.8, abs=1e-9)


@pytest.mark.parametrize("key,value,msg", [
    ("sensing_range", -1.0, "sensing_range"), ("unseen_obstacle_speed", -0.1, "unseen_obstacle_speed"),
    ("unseen_obstacle_radius", float("nan"), "unseen_obstacle_radius"), ("sensing_range", 0.7, "must exceed"),
    ("unseen_obstacle_window", -1.0, "unseen_obstacle_window"), ("uncertified_selection", "max", "uncertified"),
    ("uncertified_hysteresis", -0.1, "uncertified_hysteresis")])
def test_bad_values_name_the_key(key, value, msg):
    with pytest.raises(ConfigError, match=msg):
        build_filter(cfg(**{key: value}))
