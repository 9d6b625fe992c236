"""MI-MPC baseline (plcbf_ros/methods/mi_mpc.py) against independent computations: a NumPy double
integrator rollout (exact for held inputs) and finite differences, and brute-force enumeration of
the maneuvers with one continuous LP each (scipy.optimize.linprog, no binaries, no big-M)."""
from pathlib import Path

import numpy as np
import pytest
from scipy.optimize import linprog

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.methods import mi_mpc

REPO = Path(__file__).resolve().parents[2]
CFG = REPO / "config"

# double integrator of config/double_integrator.yaml: a_max 0.5, dt 0.05, horizon 5 s, robot 0.55 m
A_MAX, DT, N, R_ROBOT, V_EPS = 0.5, 0.05, 100, 0.55, 0.1
LO, HI = np.full(2, -A_MAX), np.full(2, A_MAX)


@pytest.fixture(scope="module")
def di():
    f = load_filter(CFG / "double_integrator.yaml", overrides={"method": "mi_mpc"})
    assert f.policy_names == ("nominal", "stop", "up", "down")
    assert (f.spec.horizon_steps, f.spec.dt, float(f.params.barrier_margin)) == (N, DT, 0.0)
    return f


def snap(obstacles):
    return make_snapshot(obstacles, 1.0, 8)


# ---------------------------------------------------------------- independent NumPy double integrator
def np_policy(name, x, u_nom):
    if name == "nominal":
        u = u_nom
    elif name == "stop":
        u = -A_MAX * np.clip(x[2:4] / V_EPS, -1.0, 1.0)
    elif name == "up":
        u = np.array([0.0, A_MAX])
    else:
        u = np.array([0.0, -A_MAX])
    return np.clip(u, LO, HI)


def np_rollout(x, u_first, name, u_nom, steps=N + 1):
    """States x_0 .. x_steps: u_first held over the first dt, then the policy (sampled, held)."""
    xs = [np.asarray(x, float)]
    for k in range(steps):
        z = xs[-1]
        u = u_first if k == 0 else np_policy(name, z, u_nom)
        xs.append(np.concatenate([z[:2] + z[2:] * DT + 0.5 * u * DT ** 2, z[2:] + u * DT]))
    return np.array(xs)


def np_h(xs, obstacles):
    obs = np.asarray(obstacles, float)
    d = np.linalg.norm(xs[:, None, :2] - obs[None, :, :2], axis=2) - obs[None, :, 6] - R_ROBOT
    return d.min(axis=1)


# ---------------------------------------------------------------- brute force: one LP per maneuver
def brute_force(h_rows, g_rows, u_pol, u_nom, lo, hi, eps):
    """min sum_j w_j |u_j - u_nom_j| over the box s.t. h_ik + g_ik (u - pi_i) >= eps for all k, per
    maneuver (variables u, t); returns the objective per maneuver (inf: infeasible) and the minimisers."""
    P, K, m = g_rows.shape
    w = 2.0 / (hi - lo)
    objs, us = np.full(P, np.inf), [None] * P
    for i in range(P):
        # -g u <= h - eps - g pi ;  u - t <= u_nom ; -u - t <= -u_nom
        A = np.vstack([np.hstack([-g_rows[i], np.zeros((K, m))]),
                       np.hstack([np.eye(m), -np.eye(m)]), np.hstack([-np.eye(m), -np.eye(m)])])
        b = np.concatenate([h_rows[i] - eps - g_rows[i] @ u_pol[i], u_nom, -u_nom])
        res = linprog(np.concatenate([np.zeros(m), w]), A_ub=A, b_ub=b,
                      bounds=[(l, u) for l, u in zip(lo, hi)] + [(0, None)] * m, method="highs")
        if res.status == 0:
            objs[i], us[i] = res.fun, res.x[:m]
        else:
            assert res.status == 2, res.message
    return objs, us


def check_against_brute_force(objs, mi_obj, mi_u, mi_sel, feasible, g_rows, h_rows, u_pol, eps):
    best = np.min(objs)
    if not np.isfinite(best):
        assert not feasible
        return "infeasible"
    assert feasible
    # HiGHS stops at a relative MIP gap of 1e-4
    assert best - 1e-7 <= mi_obj <= best * (1 + 1.01e-4) + 1e-7
    assert objs[mi_sel] <= best * (1 + 1.01e-4) + 1e-7           # the chosen maneuver attains it
    second = np.partition(objs, 1)[1] if len(objs) > 1 else np.inf
    if second > best * (1 + 1e-3) + 1e-6:
        assert mi_sel == int(np.argmin(objs))
    rows = h_rows[mi_sel] + g_rows[mi_sel] @ (mi_u - u_pol[mi_sel])
    assert np.all(rows >= eps - 1e-6)
    return "positive" if best > 1e-6 else "zero"


# ---------------------------------------------------------------- tests
def test_sample_indices():
    assert mi_mpc.sample_indices(100, 4) == tuple(range(1, 102, 4))
    assert mi_mpc.sample_indices(80, 4)[-1] == 81 and mi_mpc.sample_indices(10, 4) == (1, 5, 9, 11)
    assert mi_mpc.sample_indices(3, 1) == (1, 2, 3, 4)


def test_rows_match_numpy_rollout_and_finite_differences(di):
    obstacles = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [1.5, 2.2, 0.0, 0.0, 0.0, 0.0, 0.6]]
    x = np.array([-3.2, 0.4, 1.13, 0.27])        # no velocity lands exactly on the stop law's kink |v| = v_eps
    u_nom = np.array([0.2, -0.35])
    an = di.analyze(x, snap(obstacles), u_nom)
    ks = np.asarray(di.sample_indices)
    for i, name in enumerate(di.policy_names):
        pi = np_policy(name, x, u_nom)
        np.testing.assert_allclose(an.u_policy[i], pi, atol=1e-12)
        own = np_rollout(x, pi, name, u_nom)
        np.testing.assert_allclose(an.rollouts[i], own[:N + 1], atol=1e-9)
        np.testing.assert_allclose(an.H[i], np_h(own[:N + 1], obstacles).min(), atol=1e-9)
        np.testing.assert_allclose(an.h_rows[i], np_h(own, obstacles)[ks], atol=1e-9)
        d = 1e-6
        for j in range(2):
            e = np.eye(2)[j] * d
            fd = (np_h(np_rollout(x, pi + e, name, u_nom), obstacles)[ks]
                  - np_h(np_rollout(x, pi - e, name, u_nom), obstacles)[ks]) / (2 * d)
            np.testing.assert_allclose(an.g_rows[i, :, j], fd, atol=1e-6)
        assert np.max(np.abs(an.g_rows[i])) > 1e-3          # the first input does move the samples


def test_only_feasible_maneuver_is_chosen(di):
    """Robot at 2 m/s toward an obstacle just below its path: stopping, holding the nominal and
    evading downward collide whatever the first input (NumPy, 5 x 5 grid over the box); only 'up' clears."""
    obstacles = [[0.0, -0.8, 0.0, 0.0, 0.0, 0.0, 1.0]]
    x = np.array([-4.0, 0.0, 2.0, 0.0])
    u_nom = np.array([0.3, 0.0])
    grid = [np.array([a, b]) for a in np.linspace(-A_MAX, A_MAX, 5) for b in np.linspace(-A_MAX, A_MAX, 5)]
    for name in ("nominal", "stop", "down"):
        assert all(np_h(np_rollout(x, u0, name, u_nom)[1:], obstacles).min() < 0 for u0 in grid), name
    up = di.policy_names.index("up")
    assert np_h(np_rollout(x, np_policy("up", x, u_nom), "up", u_nom), obstacles).min() > 0.05
    u, info = di.step(x, snap(obstacles), u_nom)
    assert int(info.selected) == up and int(info.status) == Status.OK and bool(info.qp_feasible)
    assert np.all(u >= LO) and np.all(u <= HI)
    assert np_h(np_rollout(x, u, "up", u_nom), obstacles).min() > 0      # the command, exactly rolled out
    assert list(np.flatnonzero(info.safe)) == [up]
    assert di.last_candidates == 1


def test_nominal_is_kept_when_its_rollout_is_safe(di):
    obstacles = [[20.0, 20.0, 0.0, 0.0, 0.0, 0.0, 1.0]]
    rng = np.random.default_rng(5)
    for _ in range(3):
        x = np.concatenate([rng.uniform(-5, 5, 2), rng.uniform(-0.5, 0.5, 2)])
        u_nom = rng.uniform(-A_MAX, A_MAX, 2)
        assert np_h(np_rollout(x, u_nom, "nominal", u_nom), obstacles).min() > 1.0
        u, info = di.step(x, snap(obstacles), u_nom)
        np.testing.assert_allclose(u, u_nom, atol=1e-9)
        assert int(info.status) == Status.OK and bool(info.qp_feasible)
        assert di.last_objective == pytest.approx(0.0, abs=1e-9) and float(info.intervention) < 1e-9


def near_critical_instance(rng):
    """A double-integrator state whose stopping rollout just grazes an obstacle (NumPy bisection on
    the start distance), so that the first input matters."""
    v = rng.uniform(0.8, 1.6)
    ang = rng.uniform(-0.25, 0.25)
    direction = np.array([np.cos(ang), np.sin(ang)])
    offset = rng.uniform(-0.6, 0.6)
    obstacles = [[0.0, offset, 0.0, 0.0, 0.0, 0.0, 1.0],
                 [rng.uniform(0.0, 2.0), offset + rng.choice([-1, 1]) * rng.uniform(1.8, 2.6), 0, 0, 0, 0, 0.5]]
    target = rng.uniform(0.005, 0.04)
    lo_d, hi_d = 1.6, 8.0
    for _ in range(50):
        d = 0.5 * (lo_d + hi_d)
        x = np.concatenate([-d * direction, v * direction])
        hmin = np_h(np_rollout(x, np_policy("stop", x, None), "stop", None), obstacles).min()
        lo_d, hi_d = (d, hi_d) if hmin < target else (lo_d, d)
    return x, obstacles, rng.uniform(-A_MAX, A_MAX, 2)


def test_brute_force_enumeration_double_integrator(di):
    rng = np.random.default_rng(11)
    kinds = []
    for _ in range(8):
        x, obstacles, u_nom = near_critical_instance(rng)
        an = di.analyze(x, snap(obstacles), u_nom)
        u, info = di.step(x, snap(obstacles), u_nom)
        objs, _ = brute_force(an.h_rows, an.g_rows, an.u_policy, an.u_nom, LO, HI, 0.0)
        kinds.append(check_against_brute_force(objs, di.last_objective, u, int(info.selected), bool(info.qp_feasible),
                                               an.g_rows, an.h_rows, an.u_policy, 0.0))
        # LgH, LfH: H + dt (LfH + LgH u) is the linearised value of the active kept sample under u
        k = np.argmin(an.h_rows, axis=1)
        lin = an.h_rows[np.arange(4), k] + np.einsum("pm,pm->p", an.g_rows[np.arange(4), k], u - an.u_policy)
        np.testing.assert_allclose(info.H + DT * (info.LfH + info.LgH @ u), lin, atol=1e-9)
    assert kinds.count("positive") >= 3, kinds


def test_brute_force_enumeration_synthetic_rows():
    """build_milp + solve_milp on random linearised rows (P = 6 maneuvers, K = 5 samples, m = 2, 3,
    asymmetric boxes, eps > 0) against one LP per maneuver; some instances infeasible for the solver,
    some with every maneuver eliminated before it."""
    rng = np.random.default_rng(2)
    kinds, picks_not_largest_h = [], 0
    for trial in range(30):
        m = 2 + trial % 2
        P, K = 6, 5
        lo = -rng.uniform(0.5, 2.0, m)
        hi = rng.uniform(0.5, 2.0, m)
        h_rows = rng.uniform(-0.3, 1.0, (P, K)) if trial % 3 else rng.uniform(-1.2, 0.2, (P, K))
        g_rows = rng.normal(0.0, 0.5, (P, K, m))
        u_pol = rng.uniform(lo, hi, (P, m))
        u_nom = rng.uniform(lo * 1.2, hi * 1.2)            # sometimes outside the box
        eps = 0.05
        prob = mi_mpc.build_milp(h_rows, g_rows, u_pol, u_nom, lo, hi, eps)
        objs, _ = brute_force(h_rows, g_rows, u_pol, u_nom, lo, hi, eps)
        if prob is None:
            assert not np.any(np.isfinite(objs))
            kinds.append("eliminated")
            continue
        u, sel, obj, _, label = mi_mpc.solve_milp(prob, m, 5.0)
        kinds.append(check_against_brute_force(objs, obj, u, sel, u is not None, g_rows, h_rows, u_pol, eps))
        if u is not None:
            assert label == "optimal" and np.all(u >= lo - 1e-9) and np.all(u <= hi + 1e-9)
            H = h_rows.min(axis=1)
            picks_not_largest_h += int(sel != int(np.argmax(H)))
            # the tight big-M rows never cut off a point of the box for a maneuver not chosen
            M = eps - h_rows + np.einsum("pkm,pm->pk", g_rows, u_pol) - np.minimum(g_rows * lo, g_rows * hi).sum(2)
            assert prob.rows == int(np.sum((M > 0) & prob.candidates[:, None]))
    assert kinds.count("positive") >= 8 and kinds.count("infeasible") >= 1 and kinds.count("eliminated") >= 1, kinds
    assert picks_not_largest_h >= 3


def test_same_result_with_highs_defaults():
    """The extra HiGHS option (no feasibility jump) changes time, not the optimum."""
    rng = np.random.default_rng(4)
    for _ in range(5):
        P, K, m = 5, 4, 2
        args = (rng.uniform(-0.2, 1.0, (P, K)), rng.normal(0, 0.5, (P, K, m)), rng.uniform(-1, 1, (P, m)),
                rng.uniform(-1, 1, m), -np.ones(m), np.ones(m), 0.05)
        prob = mi_mpc.build_milp(*args)
        if prob is None:
            continue
        a = mi_mpc.solve_milp(prob, m, 5.0)
        b = mi_mpc.solve_milp(prob, m, 5.0, options={})
        assert (a[0] is None) == (b[0] is None)
        if a[0] is not None:
            assert a[2] == pytest.approx(b[2], rel=2e-4, abs=1e-8)


# ---------------------------------------------------------------- faults
FAR_OBS = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]


def assert_command_ok(u):
    assert u.shape == (2,) and np.all(np.isfinite(u)) and np.all(u >= LO) and np.all(u <= HI)


def test_nonfinite_state_and_snapshot(di):
    x = np.array([-3.0, 0.2, 0.5, 0.0])
    u, info = di.step(np.array([np.nan, 0.0, 0.0, 0.0]), snap(FAR_OBS), np.array([0.1, 0.1]))
    assert int(info.status) == Status.NONFINITE_STATE and not info.qp_feasible
    np.testing.assert_array_equal(u, np.clip(np.asarray(di.params.fallback_u), LO, HI))
    bad = [[0.0, np.inf, 0.0, 0.0, 0.0, 0.0, 1.0]]
    u, info = di.step(x, snap(bad), np.array([0.1, 0.1]))
    assert int(info.status) == Status.NONFINITE_SNAPSHOT and di.last_solver_status == "skipped"
    assert_command_ok(u)


def test_nonfinite_nominal(di):
    x = np.array([-3.0, 0.2, 0.5, 0.0])
    u, info = di.step(x, snap(FAR_OBS), np.array([np.nan, 0.1]))
    assert int(info.status) == Status.NONFINITE_NOMINAL
    assert_command_ok(u)
    best = int(np.argmax(info.H))
    np.testing.assert_allclose(info.u_nom, info.u_policy[best])
    assert np.all(np.isfinite(info.H)) and bool(info.qp_feasible)


def test_no_maneuver_feasible_gives_best_policy(di):
    x = np.array([-1.8, 0.0, 2.0, 0.0])                  # 0.25 m from contact at 2 m/s: everything collides
    u, info = di.step(x, snap(FAR_OBS), np.array([0.5, 0.0]))
    assert not np.any(info.safe)
    assert int(info.status) == Status.NO_SAFE_POLICY and not info.qp_feasible
    best = int(np.argmax(info.H))
    assert int(info.selected) == best
    np.testing.assert_allclose(u, info.u_policy[best])
    assert_command_ok(u)


def test_infeasible_with_certified_maneuver(di):
    """eps larger than the current clearance: no row set can hold at k = 1 while H > 0 (QP_INFEASIBLE)."""
    saved = di.params
    try:
        di.params = saved._replace(barrier_margin=0.5)
        x = np.array([-1.85, 0.0, 0.0, 0.0])             # h(x) = 0.3 m, at rest
        u, info = di.step(x, snap(FAR_OBS), np.array([0.0, 0.0]))
        assert np.any(info.safe)
        assert int(info.status) == Status.QP_INFEASIBLE and not info.qp_feasible
        assert di.last_solver_status == "no_candidate"
        np.testing.assert_allclose(u, info.u_policy[int(np.argmax(info.H))])
    finally:
        di.params = saved


@pytest.mark.parametrize("outcome", ["raise", "timeout", "nan"])
def test_solver_failure_falls_back(di, monkeypatch, outcome):
    def broken(prob, options):
        if outcome == "raise":
            raise RuntimeError("solver crashed")
        if outcome == "timeout":
            return 1, None, None, 0                      # time limit without an incumbent
        return 0, np.full(prob.c.shape, np.nan), np.nan, 1

    monkeypatch.setattr(mi_mpc, "_highs", broken)
    x = np.array([-3.0, 0.2, 0.5, 0.0])
    u, info = di.step(x, snap(FAR_OBS), np.array([0.1, 0.1]))
    assert np.any(info.safe)
    assert int(info.status) == Status.QP_INFEASIBLE and not info.qp_feasible
    best = int(np.argmax(info.H))
    np.testing.assert_allclose(u, info.u_policy[best])
    assert_command_ok(u)
    assert di.last_solver_status == {"raise": "failed", "timeout": "time_limit", "nan": "failed"}[outcome]


def test_bad_options():
    f = load_filter(CFG / "double_integrator.yaml", overrides={"method": "mi_mpc"})
    for kw in ({"stride": 0}, {"stride": 1.5}, {"time_limit": 0.0}, {"time_limit": float("nan")}):
        with pytest.raises(ValueError):
            mi_mpc.MIMPCFilter(f.spec, f.params, **kw)


# ---------------------------------------------------------------- configs by name
def check_step(f, x, snapshot, u_nom, plan=None, path=None):
    u, info = f.step(x, snapshot, u_nom, plan, path)
    P = len(f.policy_names)
    lo, hi = np.asarray(f.params.u_min), np.asarray(f.params.u_max)
    assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)
    assert info.H.shape == (P,) and info.u_policy.shape == (P, f.m) and info.LgH.shape == (P, f.m)
    assert np.all(np.isnan(info.grad_H)) and float(info.verify_scale) == 1.0
    assert 0 <= int(info.selected) < P
    assert f.stats["solver_status"] in ("optimal", "time_limit", "no_candidate")
    return u, info


def test_double_integrator_by_name(di):
    assert type(di).__name__ == "MIMPCFilter" and di.stride == 4 and di.time_limit == 2.0
    _, info = check_step(di, np.array([-3.0, 0.3, 0.8, 0.0]), snap(FAR_OBS), np.array([0.2, 0.0]))
    assert info.rollouts.shape == (4, N + 1, 4) and int(info.status) == Status.OK


def test_highway_by_name():
    from plcbf_ros.scenarios.highway import HighwayWorld

    f = load_filter(CFG / "highway.yaml", overrides={"method": "mi_mpc", "mi_mpc_stride": 6,
                                                     "mi_mpc_time_limit": 0.5})
    assert f.stride == 6 and f.time_limit == 0.5 and len(f.policy_names) == 4
    world = HighwayWorld()
    x = world.x0
    s = make_snapshot(world.visible_obstacles(x, 0.0), world.friction(x), f.spec.max_obstacles)
    _, info = check_step(f, x, s, np.array([0.0, 100.0]))
    assert int(info.status) == Status.OK


def test_quadrotor_by_name():
    from plcbf_ros.scenarios.quadrotor import WarehouseWorld, WaypointPlanner

    f = load_filter(CFG / "quadrotor.yaml", overrides={"method": "mi_mpc", "verify_step": None, "library_file": "quadrotor_library.yaml", "library_count": 8})
    assert len(f.policy_names) == 9
    world = WarehouseWorld.sampled(np.random.default_rng([0, 0]))
    planner = WaypointPlanner(waypoints=world.waypoints)
    x = world.x0.copy()
    u_nom = planner.command(x)
    s = make_snapshot(world.visible_obstacles(x, 0.0), 1.0, f.spec.max_obstacles, reference_position=x[:2])
    u, info = check_step(f, x, s, u_nom, path=planner.path)
    assert info.rollouts.shape == (9, f.spec.horizon_steps + 1, 2)     # rollout_output: positions
    assert int(info.status) == Status.OK
