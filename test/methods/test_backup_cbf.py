"""Backup CBF (plcbf_ros/methods/backup_cbf.py) against independent computations: NumPy rollouts of the
backup written from the model equations, central finite differences of their h_k (never the filter's
own AD path), scipy SLSQP / linprog for the QP, and the fault rules of base.py."""
from pathlib import Path

import jax
import numpy as np
import pytest
from scipy.optimize import linprog, minimize

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.methods.backup_cbf import BackupCBFFilter
from plcbf_ros.models.base import Env

REPO = Path(__file__).resolve().parents[2]
DI_CFG = REPO / "config" / "double_integrator.yaml"
HW_CFG = REPO / "config" / "highway.yaml"
QUAD_CFG = REPO / "config" / "quadrotor.yaml"

# double integrator of config/double_integrator.yaml with its stop policy (double_integrator_library.yaml)
A_MAX, V_EPS, RR, DT, N, ALPHA = 0.5, 0.1, 0.55, 0.05, 100, 1.0
DI_STOP = {"method": "backup_cbf", "backup_policy": "stop"}


# ------------------------------------------------------------------ NumPy reference (double integrator)
def di_stop(x):
    """pi_stop = -a_max clip(v / v_eps, -1, 1) per axis, inside the box."""
    return np.clip(-A_MAX * np.clip(x[2:4] / V_EPS, -1.0, 1.0), -A_MAX, A_MAX)


def di_rk4(x, u, dt=DT):
    """p' = v, v' = u with u held over dt (classical RK4)."""
    def xdot(z):
        return np.concatenate([z[2:4], u])
    k1 = xdot(x)
    k2 = xdot(x + 0.5 * dt * k1)
    k3 = xdot(x + 0.5 * dt * k2)
    k4 = xdot(x + dt * k3)
    return x + dt / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def di_rollout(x0, steps, u_first=None):
    """States 0..steps of the stop backup (policy held per step), the first input optionally u_first."""
    xs = [np.asarray(x0, float)]
    for k in range(steps):
        u = di_stop(xs[-1]) if (k > 0 or u_first is None) else np.asarray(u_first, float)
        xs.append(di_rk4(xs[-1], u))
    return np.array(xs)


def np_h(x, t, obstacles, radius, pos=(0, 1), halfplanes=(), lower=None, upper=None):
    """Hard min of obstacle clearances (constant-velocity centres at time t), half-planes and bounds."""
    p = x[list(pos)]
    vals = [np.linalg.norm(p - (o[:2] + t * o[3:5])) - o[6] - radius for o in np.atleast_2d(obstacles)]
    vals += [hp[0] * p[0] + hp[1] * p[1] - hp[3] - radius for hp in halfplanes]
    if lower is not None:
        vals += list(x - lower) + list(upper - x)
    return min(vals) if vals else 1e6


def sampled_rows(rollout, policy, h_of, x, ks, alpha, eps, dt, m, du, terminal=None):
    """Reference rows a . u >= b of the sampled condition from central differences in the held input.

    rollout(x, steps, u_first) -> states; h_of(state, t) -> h; terminal: optional h_S(state)."""
    def nxt(u):
        xs = rollout(x, len(ks) and int(ks[-1]) + 1, u)
        vals = [h_of(xs[k + 1], (k + 1) * dt) for k in ks]
        if terminal is not None:
            vals.append(terminal(xs[ks[-1] + 1]))
        return np.array(vals)

    pi = policy(x)
    xs0 = rollout(x, int(ks[-1]), None)
    now = np.array([h_of(xs0[k], k * dt) for k in ks] + ([terminal(xs0[ks[-1]])] if terminal is not None else []))
    J = np.stack([(nxt(pi + du[j] * e) - nxt(pi - du[j] * e)) / (2 * du[j]) for j, e in enumerate(np.eye(m))], 1)
    hn = nxt(pi)
    a = J / dt
    lfh = (hn - now - J @ pi) / dt
    return a, -alpha * (now - eps) - lfh, now


@pytest.fixture(scope="module")
def di():
    return load_filter(DI_CFG, overrides=DI_STOP)


@pytest.fixture(scope="module")
def di_terminal():
    return load_filter(DI_CFG, overrides={**DI_STOP, "backup_cbf_terminal_speed": 0.6})


@pytest.fixture(scope="module")
def hw_stop():
    return load_filter(HW_CFG, overrides={"method": "backup_cbf", "backup_policy": "stop"})


def di_h(obstacles):
    return lambda z, t: np_h(z, t, obstacles, RR)


X_AHEAD = np.array([0.0, 0.1, 1.53, 0.0])    # v_x never sits on the stop law's kink |v| = v_eps at a sample
OBS_AHEAD = np.array([[4.5, 0.0, 0.0, -0.1, 0.0, 0.0, 0.5], [3.0, 2.0, 0.0, 0.0, -0.1, 0.0, 0.4]])   # both moving


# ------------------------------------------------------------------ sensitivities
def test_sampled_rows_match_finite_differences_di(di):
    """Every row of the sampled condition (dh_k^+/du by AD through the rollout) vs central differences
    of an independent NumPy rollout, including a moving obstacle."""
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    an = di.analyze(X_AHEAD, snap, np.zeros(2))
    ks = np.arange(N + 1)
    a, b, now = sampled_rows(di_rollout, di_stop, di_h(OBS_AHEAD), X_AHEAD, ks, ALPHA, 0.0, DT, 2, [1e-6, 1e-6])
    assert an.a.shape == (N + 1, 2)
    assert np.max(np.abs(a)) > 0.1                          # the obstacles are felt
    np.testing.assert_allclose(an.a, a, atol=1e-6)
    np.testing.assert_allclose(an.b, b, atol=1e-6)
    assert an.H[0] == pytest.approx(now.min(), abs=1e-10)
    np.testing.assert_allclose(an.u_policy[0], di_stop(X_AHEAD), atol=1e-14)
    np.testing.assert_allclose(an.rollouts[0], di_rollout(X_AHEAD, N), atol=1e-10)


def test_continuous_rows_stride_and_terminal_match_finite_differences_di():
    """cbf_condition 'continuous' with stride 7 and a terminal set: L_g h_k (tangents g_j) and
    L_f h_k + dh_k/dt (tangent (f, 1) in (x, t)) vs central differences of the NumPy rollout."""
    flt = load_filter(DI_CFG, overrides={**DI_STOP, "cbf_condition": "continuous", "backup_cbf_stride": 7,
                                         "backup_cbf_terminal_speed": 0.6})
    x = np.array([0.0, 0.1, 2.43, 0.31])          # no sample on the stop law's kink |v_i| = v_eps
    obs = OBS_AHEAD.copy()
    obs[0, :2] = [7.5, 0.0]
    obs[0, 3] = -0.4                                         # moving: dh/dt != 0
    an = flt.analyze(x, make_snapshot(obs, max_obstacles=8), np.zeros(2))
    ks = np.array(list(range(0, N + 1, 7)) + [N])
    assert an.a.shape == (len(ks) + 1, 2) and flt.n_rows == len(ks) + 1

    def vals(z, t0):
        xs = di_rollout(z, N)
        return np.array([np_h(xs[k], t0 + k * DT, obs, RR) for k in ks] + [0.6 - np.linalg.norm(xs[N, 2:])])

    f = np.concatenate([x[2:], np.zeros(2)])
    dirs = [(np.array([0, 0, 1.0, 0]), 0.0), (np.array([0, 0, 0, 1.0]), 0.0), (f, 1.0)]
    d = 1e-6
    J = np.stack([(vals(x + d * dx, d * dt) - vals(x - d * dx, -d * dt)) / (2 * d) for dx, dt in dirs], 1)
    h0 = vals(x, 0.0)
    np.testing.assert_allclose(an.a, J[:, :2], atol=1e-6)
    np.testing.assert_allclose(an.lfh, J[:, 2], atol=1e-6)
    np.testing.assert_allclose(an.b, -ALPHA * h0 - J[:, 2], atol=1e-6)
    assert abs(J[-1, 0]) > 1e-3 and np.max(np.abs(J[:-1, 2])) > 0.1   # terminal row and the drift are not trivial


def test_sampled_rows_match_finite_differences_highway(hw_stop):
    """Highway vehicle (rk2, 8 states, input rates of very different scales) with the brake backup:
    rows vs central differences of a NumPy-loop rollout (model.f/g evaluated per stage, the brake law
    and the box written out here), an obstacle and the sideslip bound both active along the rollout."""
    model = hw_stop.spec.model
    f_j, g_j = jax.jit(model.f), jax.jit(model.g)
    env = Env(mu=np.asarray(1.0))                  # the snapshot's friction below
    lo, hi = np.asarray(model.u_min), np.asarray(model.u_max)
    proj = jax.jit(model.project)

    def brake(x):                     # highway_library.yaml stop: tau_brake -4000; defaults k_delta 8, k_tau 20
        return np.clip([8.0 * (0.0 - x[6]), 20.0 * (-4000.0 - x[7])], lo, hi)

    def xdot(z, u):
        return np.asarray(f_j(z, env)) + np.asarray(g_j(z, env)) @ u

    def rollout(x0, steps, u_first=None):
        xs = [np.asarray(x0, float)]
        for k in range(steps):
            u = brake(xs[-1]) if (k > 0 or u_first is None) else np.asarray(u_first, float)
            z = xs[-1]
            xs.append(np.asarray(proj(z + DT * xdot(z + 0.5 * DT * xdot(z, u), u))))   # explicit midpoint
        return np.array(xs)

    obs = np.array([[19.5, 0.0, 0.0, 8.0, 0.0, 0.0, 1.5]])
    lower = np.array([-1e9, -1e9, -1e9, -2.0, -np.pi / 4, -1e9, -1e9, -1e9])
    halfplanes = [(0.0, 1.0, 0.0, -6.6), (0.0, -1.0, 0.0, -6.6)]

    def h_of(z, t):
        return np_h(z, t, obs, 1.6, halfplanes=halfplanes, lower=lower, upper=-lower)

    # beta != 0: no tie of its two bounds; the torque does not reach tau_max exactly at a sample (a kink of
    # the model's projection) under the saturated brake-torque rate
    x = np.array([0.0, 0.5, 0.01, 0.0, 0.02, 18.0, 0.0, -130.0])
    an = hw_stop.analyze(x, make_snapshot(obs, max_obstacles=4), np.zeros(2))
    ks = np.arange(61)
    a, b, now = sampled_rows(rollout, brake, h_of, x, ks, 0.5, 0.05, DT, 2, [1e-6, 1e-2])
    scale = hi - lo
    np.testing.assert_allclose(an.a * scale, a * scale, atol=1e-4, rtol=1e-5)
    np.testing.assert_allclose(an.b, b, atol=1e-4, rtol=1e-6)
    assert an.H[0] == pytest.approx(now.min(), abs=1e-9)
    assert 0 < an.H[0] < np.pi / 4 - 0.1 and int(np.argmin(now)) == 60   # the obstacle, active at the end
    assert np.max(np.abs(a[:, 1])) * scale[1] > 1e-3     # the torque rate matters there


# ------------------------------------------------------------------ the QP
def test_command_satisfies_every_row_and_the_box(di):
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    u_nom = np.array([0.5, 0.0])
    a, b, _ = sampled_rows(di_rollout, di_stop, di_h(OBS_AHEAD), X_AHEAD, np.arange(N + 1), ALPHA, 0.0, DT, 2,
                           [1e-6, 1e-6])
    assert np.sum(a @ u_nom < b - 1e-6) >= 5                # the nominal violates several rows
    u, info = di.step(X_AHEAD, snap, u_nom)
    assert info.status == Status.OK and info.qp_feasible
    assert np.all(a @ u >= b - 1e-6)                         # every rollout row (independent rows)
    assert np.all(u >= -A_MAX - 1e-12) and np.all(u <= A_MAX + 1e-12)
    assert info.intervention == pytest.approx(np.linalg.norm(u - u_nom))
    k = int(np.argmin(np.array([np_h(z, i * DT, OBS_AHEAD, RR) for i, z in enumerate(di_rollout(X_AHEAD, N))])))
    np.testing.assert_allclose(info.LgH[0], a[k], atol=1e-6)  # reported row: the minimising sample's
    assert info.H.shape == (1,) and info.u_policy.shape == (1, 2) and np.all(np.isnan(info.grad_H))
    assert info.rollouts.shape == (1, N + 1, 4) and info.selected == 0 and info.verify_scale == 1.0


def test_all_rows_slack_returns_the_nominal(di):
    snap = make_snapshot(np.array([[40.0, 30.0, 0, 0, 0, 0, 0.5]]), max_obstacles=8)
    x = np.array([0.0, 0.0, 0.5, -0.2])
    u_nom = np.array([0.2, -0.1])
    an = di.analyze(x, snap, u_nom)
    assert np.all(an.a @ u_nom > an.b)
    u, info = di.step(x, snap, u_nom)
    np.testing.assert_allclose(u, u_nom, atol=1e-12)
    assert info.status == Status.OK and info.intervention < 1e-12 and info.volume[0] == pytest.approx(1.0)


@pytest.mark.parametrize("u_nom", [[0.5, 0.0], [0.5, -0.5], [0.1, 0.45]])
def test_qp_matches_slsqp(di, u_nom):
    """min ||u - u_nom||^2 over the filter's rows and the box, solved independently (SLSQP from the best
    feasible point of a grid)."""
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    u_nom = np.asarray(u_nom, float)
    an = di.analyze(X_AHEAD, snap, u_nom)
    g = np.linspace(-A_MAX, A_MAX, 201)
    U = np.stack(np.meshgrid(g, g), -1).reshape(-1, 2)
    ok = np.all(U @ an.a.T >= an.b - 1e-12, axis=1)
    assert ok.any()
    start = U[ok][np.argmin(np.sum((U[ok] - u_nom) ** 2, axis=1))]
    res = minimize(lambda u: np.sum((u - u_nom) ** 2), start, jac=lambda u: 2 * (u - u_nom), method="SLSQP",
                   bounds=[(-A_MAX, A_MAX)] * 2,
                   constraints=[{"type": "ineq", "fun": lambda u: an.a @ u - an.b, "jac": lambda u: an.a}],
                   options={"ftol": 1e-14, "maxiter": 500})
    assert res.success
    u, info = di.step(X_AHEAD, snap, u_nom)
    np.testing.assert_allclose(u, res.x, atol=1e-6)
    assert np.sum((u - u_nom) ** 2) <= res.fun + 1e-9


def test_qp_backend_qpsolvers_selects_the_spec_solver(di):
    """qp_backend 'qpsolvers' hands the choice to qp_solver (quadprog here: a different active-set code,
    the same solution as the default daqp); a replaced fallback_command reaches the host side."""
    flt = load_filter(DI_CFG, overrides={**DI_STOP, "qp_backend": "qpsolvers", "qp_solver": "quadprog"})
    assert flt.solver == "quadprog" and di.solver == "daqp"
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    u_nom = np.array([0.1, 0.45])
    u_q, info_q = flt.step(X_AHEAD, snap, u_nom)
    u_d, _ = di.step(X_AHEAD, snap, u_nom)
    assert info_q.qp_feasible and np.linalg.norm(u_q - u_nom) > 0.05
    np.testing.assert_allclose(u_q, u_d, atol=1e-9)
    flt.params = flt.params._replace(fallback_u=np.array([0.2, -0.1]))
    u, info = flt.step(np.full(4, np.nan), snap, u_nom)
    np.testing.assert_array_equal(u, [0.2, -0.1])


# ------------------------------------------------------------------ terminal set
def test_terminal_row_present_or_absent(di, di_terminal):
    """At 3 m/s the stop backup cannot stop within 5 s (|v_N| ~ 0.5): the terminal set |v| <= 0.6 adds
    one row (checked against differences of 0.6 - |v| of the NumPy rollout) that the accelerating nominal
    violates; without it the nominal passes unchanged (no obstacles)."""
    x = np.array([0.0, 0.0, 3.0, 0.0])
    snap = make_snapshot(None, max_obstacles=8)
    u_nom = np.array([0.5, 0.0])
    an0 = di.analyze(x, snap, u_nom)
    an1 = di_terminal.analyze(x, snap, u_nom)
    assert an0.a.shape == (N + 1, 2) and an1.a.shape == (N + 2, 2)
    np.testing.assert_allclose(an1.a[:-1], an0.a, atol=1e-12)
    a, b, now = sampled_rows(di_rollout, di_stop, lambda z, t: 1e6, x, np.arange(N + 1), ALPHA, 0.0, DT, 2,
                             [1e-6, 1e-6], terminal=lambda z: 0.6 - np.linalg.norm(z[2:]))
    np.testing.assert_allclose(an1.a[-1], a[-1], atol=1e-6)
    np.testing.assert_allclose(an1.b[-1], b[-1], atol=1e-6)
    assert 0 < now[-1] < 0.2
    u0, _ = di.step(x, snap, u_nom)
    np.testing.assert_allclose(u0, u_nom, atol=1e-12)
    u1, info = di_terminal.step(x, snap, u_nom)
    assert a[-1] @ u_nom < b[-1] - 1e-3
    # only the terminal row binds: the projection of u_nom onto {a_T . u >= b_T} (inside the box here)
    proj = u_nom + (b[-1] - a[-1] @ u_nom) / (a[-1] @ a[-1]) * a[-1]
    assert np.all(np.abs(proj) <= A_MAX)
    np.testing.assert_allclose(u1, proj, atol=1e-6)
    assert info.status == Status.OK


# ------------------------------------------------------------------ faults
def test_nonfinite_state_and_snapshot_give_the_fallback(di):
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    u, info = di.step(np.array([np.nan, 0, 1.0, 0]), snap, np.array([0.3, 0.0]))
    np.testing.assert_array_equal(u, [0.0, 0.0])                        # fallback_command of the config
    assert info.status == Status.NONFINITE_STATE and not info.qp_feasible
    bad = OBS_AHEAD.copy()
    bad[0, 0] = np.inf
    u, info = di.step(X_AHEAD, make_snapshot(bad, max_obstacles=8), np.array([0.3, 0.0]))
    np.testing.assert_array_equal(u, [0.0, 0.0])
    assert info.status == Status.NONFINITE_SNAPSHOT


def test_nonfinite_nominal_uses_the_backup_input(di):
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    u, info = di.step(X_AHEAD, snap, np.array([np.nan, 0.1]))
    assert info.status == Status.NONFINITE_NOMINAL
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= A_MAX)
    np.testing.assert_allclose(info.u_nom, di_stop(X_AHEAD), atol=1e-14)
    a, b, _ = sampled_rows(di_rollout, di_stop, di_h(OBS_AHEAD), X_AHEAD, np.arange(N + 1), ALPHA, 0.0, DT, 2,
                           [1e-6, 1e-6])
    assert np.all(a @ u >= b - 1e-6)


def test_infeasible_gives_the_backup_input(di):
    """An obstacle rushing head-on (8 m/s): the backup is still certified over the horizon (H > 0) but h
    falls faster than the condition allows at the late samples, whatever the first input: the rows and the
    box have no common point (independent LP) and the backup's own input is applied."""
    x = np.array([0.0, 0.0, 1.5, 0.0])
    obs = np.array([[45.0, 0.0, 0.0, -8.0, 0.0, 0.0, 0.5]])
    a, b, now = sampled_rows(di_rollout, di_stop, di_h(obs), x, np.arange(N + 1), ALPHA, 0.0, DT, 2, [1e-6, 1e-6])
    assert now.min() > 0
    lp = linprog(np.zeros(2), A_ub=-a, b_ub=-b, bounds=[(-A_MAX, A_MAX)] * 2, method="highs")
    assert lp.status == 2                                                # infeasible
    u, info = di.step(x, make_snapshot(obs, max_obstacles=8), np.array([0.2, 0.0]))
    np.testing.assert_allclose(u, di_stop(x), atol=1e-14)
    assert info.status == Status.QP_INFEASIBLE and not info.qp_feasible and info.H[0] > 0


def test_no_safe_policy_status(di):
    x = np.array([0.0, 0.0, 1.5, 0.0])
    obs = np.array([[2.5, 0.0, 0.0, 0.0, 0.0, 0.0, 0.5]])                # cannot stop before it
    u, info = di.step(x, make_snapshot(obs, max_obstacles=8), np.array([0.0, 0.0]))
    assert info.H[0] <= 0 and not info.safe[0] and info.volume[0] == 0.0
    assert info.status in (Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE)
    assert (info.status == Status.NO_SAFE_POLICY) == bool(info.qp_feasible)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= A_MAX)


def test_construction_checks(di):
    multi = load_filter(DI_CFG)                                          # PL-CBF: four policies
    with pytest.raises(ValueError, match="exactly one policy"):
        BackupCBFFilter(multi.spec, multi.params)
    with pytest.raises(ValueError, match="stride"):
        BackupCBFFilter(di.spec, di.params, stride=0)


# ------------------------------------------------------------------ built by name
def test_load_by_name_highway_left():
    flt = load_filter(HW_CFG, overrides={"method": "backup_cbf", "backup_policy": "left"})
    assert isinstance(flt, BackupCBFFilter) and flt.policy_names == ("left",) and flt.n_rows == 61
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 15.0, 0.0, 0.0])
    obs = np.array([[30.0, 0.0, 0.0, 5.0, 0.0, 0.0, 1.5]])
    u, info = flt.step(x, make_snapshot(obs, max_obstacles=4), np.array([0.0, 100.0]))
    assert np.all(np.isfinite(u)) and np.isfinite(info.H[0]) and info.status in (Status.OK, Status.QP_INFEASIBLE)
    assert u.shape == (2,) and np.all(u >= flt.spec.model.u_min) and np.all(u <= flt.spec.model.u_max)
    flt.reset()


def test_load_by_name_quadrotor_retrace():
    """The stateful retrace backup (memory index along the path): its rollout flies back toward the
    previous waypoint."""
    flt = load_filter(REPO / "config" / "quadrotor_paper.yaml",         # the Table II baselines' 4.0 s horizon
                      overrides={"method": "backup_cbf", "library_file": "quadrotor_baseline_library.yaml",
                                 "backup_policy": "retrace", "verify_step": None})
    assert flt.policy_names == ("retrace",) and flt.n_rows == 81
    x = np.zeros(12)
    x[:2] = [30.0, 25.0]
    x[4] = 2.0                                                          # flying +y toward (30, 30)
    path = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0]])
    obs = np.array([[40.0, 20.0, 0.0, 0.0, 0.0, 0.0, 2.0], [20.0, 15.0, 0.0, 0.5, 0.0, 0.0, 1.0]])
    u, info = flt.step(x, make_snapshot(obs, max_obstacles=28), np.array([1.0, 0.0, -1.0, 0.0]), path=path)
    assert u.shape == (4,) and np.all(np.isfinite(u)) and np.isfinite(info.H[0]) and info.H[0] > 0
    assert np.all(np.abs(u) <= 10.0) and info.status in (Status.OK, Status.QP_INFEASIBLE)
    ro = info.rollouts[0]                                                # positions (rollout_output)
    assert ro.shape == (81, 2)
    target = path[1]
    assert np.linalg.norm(ro[-1] - target) < np.linalg.norm(ro[0] - target) - 3.0


def test_first_step_traces_the_analysis_once(di, monkeypatch):
    """The first step's layout of the packed analysis comes from the trace of its jitted call (as for the other
    methods, base._first_call): the analysis is traced once, not once more by jax.eval_shape (~2 s for the
    highway, ~5 s for the quadrotor), and what the steps unpack is the analysis of the module's filter."""
    import plcbf_ros.methods.backup_cbf as bc

    traced = []
    real = bc.analyze

    def counting(*a, **kw):
        traced.append(1)
        return real(*a, **kw)

    monkeypatch.setattr(bc, "analyze", counting)
    fresh = load_filter(DI_CFG, overrides=DI_STOP)
    snap = make_snapshot(OBS_AHEAD, max_obstacles=8)
    got = [fresh.analyze(X_AHEAD + dx, snap, np.zeros(2)) for dx in (0.0, 0.01)]
    assert len(traced) == 1
    monkeypatch.setattr(bc, "analyze", real)
    for dx, an in zip((0.0, 0.01), got):
        want = di.analyze(X_AHEAD + dx, snap, np.zeros(2))
        for name, a, b in zip(an._fields, an, want):
            np.testing.assert_array_equal(np.asarray(a), np.asarray(b), err_msg=name)
    u, info = fresh.step(X_AHEAD, snap, np.zeros(2))
    assert len(traced) == 1 and np.all(np.isfinite(u)) and info.status == di.step(X_AHEAD, snap, np.zeros(2))[1].status
