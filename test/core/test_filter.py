"""SafetyFilter behaviour on the shipped double-integrator configuration (paper Alg. 1, eq. 11-13)."""
import warnings

import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.scenarios.double_integrator import GoToGoalPlanner

OBSTACLE = [[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]]
PLANNER = GoToGoalPlanner()


def snap(obstacles=OBSTACLE, friction=1.0):
    return make_snapshot(obstacles, friction, max_obstacles=8)


def near_states():
    """States approaching the obstacle at the origin from the left (various offsets and speeds)."""
    out = []
    for px in (-4.0, -3.0, -2.4):
        for py in (-0.7, 0.0, 0.3, 1.2):
            for vx in (0.6, 1.2):
                for vy in (-0.3, 0.2):
                    out.append(np.array([px, py, vx, vy]))
    return out


# ---------------------------------------------------------------- exact volume (independent)
def clipped_fraction(a, b, lo, hi):
    """Fraction of the 2-D box with a . u >= b (Sutherland-Hodgman clip + shoelace)."""
    if not np.any(a):
        return 1.0 if b <= 0 else 0.0
    poly = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    out = []
    for i in range(4):
        p, q = poly[i], poly[(i + 1) % 4]
        sp, sq = a @ p - b, a @ q - b
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            out.append(p + (q - p) * (sp / (sp - sq)))
    if len(out) < 3:
        return 0.0
    x, y = np.array([p[0] for p in out]), np.array([p[1] for p in out])
    area = 0.5 * abs(x @ np.roll(y, -1) - y @ np.roll(x, -1))
    return area / np.prod(np.asarray(hi) - np.asarray(lo))


def reference_selection(x, info, alphas, lo, hi):
    """eq. 11-12 from info.H, info.grad_H and the model's f, g (continuous condition) or from
    info.LgH, info.LfH (the sampled condition, whose L_g H, L_f H test_rollout.py checks against a
    NumPy held step): returns (volumes, selected, a, b)."""
    if np.all(np.isfinite(info.grad_H)):
        f = np.array([x[2], x[3], 0.0, 0.0])
        g = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
        a = info.grad_H @ g
        b = -alphas * info.H - info.grad_H @ f
    else:
        a, b = info.LgH, -alphas * info.H - info.LfH
    safe = info.H > 0
    vol = np.array([clipped_fraction(a[i], b[i], lo, hi) if safe[i] else 0.0 for i in range(len(b))])
    if not np.any(safe):
        return vol, int(np.argmax(info.H)), a, b
    best = vol[safe].max()
    cand = safe & (vol >= best - 1e-9)
    return vol, int(np.argmax(np.where(cand, info.H, -np.inf))), a, b


# ---------------------------------------------------------------- nominal operation
def test_zero_intervention_far_from_obstacles(di_filter):
    s = snap([[20.0, 20.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    for x in (np.array([-8.0, 0.0, 0.0, 0.0]), np.array([-6.0, 0.3, 1.0, 0.1]), np.array([0.0, -3.0, 0.5, 0.5])):
        u_nom = PLANNER.command(x)
        u, info = di_filter.step(x, s, u_nom)
        assert int(info.status) == Status.OK
        assert info.H[0] > 0                       # the nominal policy is certified
        assert np.array_equal(u, u_nom)
        assert float(info.intervention) == 0.0
        assert bool(info.qp_feasible)


@pytest.fixture(params=["continuous", "sampled"])
def either_filter(request, di_filter, di_shipped):
    assert di_shipped.spec.cbf_condition == "sampled"
    return di_filter if request.param == "continuous" else di_shipped


def test_selected_is_argmax_volume_among_safe(either_filter):
    di_filter = either_filter
    lo, hi = np.asarray(di_filter.params.u_min), np.asarray(di_filter.params.u_max)
    alphas = np.asarray(di_filter.params.alphas)
    s = snap()
    selected = set()
    n_fractional = 0
    for x in near_states():
        u_nom = PLANNER.command(x)
        u, info = di_filter.step(x, s, u_nom)
        vol, sel, a, b = reference_selection(x, info, alphas, lo, hi)
        np.testing.assert_array_equal(info.safe, info.H > 0)
        np.testing.assert_allclose(info.volume, vol, atol=1e-9, rtol=0)
        assert int(info.selected) == sel, (x, info.H, info.volume, vol)
        selected.add(sel)
        n_fractional += int(np.any((vol > 1e-6) & (vol < 1 - 1e-6)))
        # the command solves eq. 13 for the selected policy when the status is OK
        if int(info.status) == Status.OK:
            assert a[sel] @ u >= b[sel] - 1e-9 * (1 + abs(b[sel]))
            assert np.all(u >= lo) and np.all(u <= hi)
            assert abs(float(info.intervention) - np.linalg.norm(u - u_nom)) <= 1e-12
    assert len(selected) >= 2, selected          # the states exercise a real choice
    assert n_fractional >= 5


# ---------------------------------------------------------------- defined fallbacks
def qp_on_segment(u_nom, a, b, lo, hi):
    """min ||u - u_nom||^2 s.t. a . u >= b, lo <= u <= hi in 2-D, independently of core/qp.py: the box
    projection if it satisfies the row, else the point of the segment {a . u = b} n box nearest to u_nom
    (the row is active at the optimum of this strictly convex problem). None if that segment is empty."""
    u = np.clip(u_nom, lo, hi)
    if a @ u >= b:
        return u
    if not np.any(a):                                     # 0 >= b fails everywhere
        return None
    p0 = a * b / (a @ a)                                  # a point of the line, d its direction
    d = np.array([-a[1], a[0]])
    t_lo, t_hi = -np.inf, np.inf
    for i in range(2):
        if abs(d[i]) < 1e-15:
            if not lo[i] <= p0[i] <= hi[i]:
                return None
            continue
        t1, t2 = sorted(((lo[i] - p0[i]) / d[i], (hi[i] - p0[i]) / d[i]))
        t_lo, t_hi = max(t_lo, t1), min(t_hi, t2)
    if t_lo > t_hi:
        return None
    t = np.clip((u_nom - p0) @ d / (d @ d), t_lo, t_hi)
    return p0 + t * d


# 1.56 m / 1.45 m from the centre of the disk (inflated radius 1.55 m) and moving towards it: no policy
# has H_T > 0, the one with the largest H_T is unique ('stop', 'up'), and its QP is feasible.
UNCERTIFIED = (np.array([-1.56, 0.3, 0.2, 0.0]), np.array([-1.45, 0.3, 0.0, -0.1]))


@pytest.mark.parametrize("x", UNCERTIFIED)
def test_no_certified_policy_uses_the_largest_H_for_the_qp(either_filter, x):
    """Alg. 1 with no certified policy: the QP (eq. 13) is solved for the policy with the largest H_T
    (status NO_SAFE_POLICY); the command is that QP's solution, not the policy's own control."""
    filt = either_filter
    lo, hi = np.asarray(filt.params.u_min), np.asarray(filt.params.u_max)
    u_nom = PLANNER.command(x)
    u, info = filt.step(x, snap(), u_nom)
    H = np.asarray(info.H)
    best = int(np.argmax(H))
    assert np.all(H <= 0) and np.sum(H >= H[best] - 1e-3) == 1, H          # nothing certified, a unique best
    assert int(info.status) == Status.NO_SAFE_POLICY and bool(info.qp_feasible)
    assert int(info.selected) == best
    _, _, a, b = reference_selection(x, info, np.asarray(filt.params.alphas), lo, hi)
    u_ref = qp_on_segment(u_nom, a[best], b[best], lo, hi)
    assert u_ref is not None
    np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-9)
    assert np.linalg.norm(u - u_nom) > 0.1 and np.linalg.norm(u - np.asarray(info.u_policy)[best]) > 1e-3


@pytest.mark.parametrize("gap,certified", [(0.0, False), (1e-9, True)])
def test_certification_boundary_is_strict(either_filter, gap, certified):
    """Certification is H_T > 0 (eq. 12), strictly: a robot at rest exactly at distance R + r from the
    obstacle (h = 0 in floating point, every policy's H_T = 0) is not certified (NO_SAFE_POLICY), one
    1e-9 m farther out is (every policy's H_T = 1e-9 > 0: at rest the minimum over the rollout is at t = 0)."""
    filt = either_filter
    r, R = 1.0, float(filt.params.constraints.robot_radius)
    x = np.array([-((r + R) + gap), 0.0, 0.0, 0.0])
    H_ref = np.hypot(x[0], x[1]) - (r + R)                    # eq. 6 at t = 0, in NumPy
    assert (H_ref == 0.0) == (gap == 0.0)
    u, info = filt.step(x, snap([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, r]]), np.zeros(2))
    H = np.asarray(info.H)
    np.testing.assert_allclose(H, H_ref, rtol=0, atol=1e-15)
    assert np.all(np.asarray(info.safe) == certified)
    assert int(info.status) == (Status.OK if certified else Status.NO_SAFE_POLICY)
    assert np.all(np.isfinite(u))


def test_no_safe_policy_inside_obstacle(di_filter):
    """Inside the disk no policy's CBF row can be met in the box: the selected (largest-H_T) policy's own
    control is applied (QP_INFEASIBLE), whose status outranks NO_SAFE_POLICY."""
    lo, hi = np.asarray(di_filter.params.u_min), np.asarray(di_filter.params.u_max)
    alphas = np.asarray(di_filter.params.alphas)
    for x in (np.array([0.2, 0.0, 0.0, 0.0]), np.array([-0.5, 0.3, 1.0, -0.2])):
        u, info = di_filter.step(x, snap(), PLANNER.command(x))
        assert np.all(info.H <= 0)
        assert int(info.status) == Status.QP_INFEASIBLE and not bool(info.qp_feasible)
        sel = int(info.selected)
        assert sel == int(np.argmax(info.H))
        _, _, a, b = reference_selection(x, info, alphas, lo, hi)
        assert qp_on_segment(PLANNER.command(x), a[sel], b[sel], lo, hi) is None       # independently infeasible
        np.testing.assert_array_equal(u, np.clip(np.asarray(info.u_policy)[sel], lo, hi))
        assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)


@pytest.mark.parametrize("x,expect_safe", [
    (np.array([-3.0, 0.8, 2.0, 0.0]), False),          # too fast: every policy grazes the obstacle
    (np.array([-11.6, 0.0, 2.0, 0.0]), True),          # H > 0 only because the horizon ends first
])
def test_qp_infeasible_uses_selected_policy(restore_params, x, expect_safe):
    filt = restore_params
    tiny = 0.01
    filt.params = filt.params._replace(u_min=jnp.asarray([-tiny, -tiny]), u_max=jnp.asarray([tiny, tiny]))
    u_nom = np.array([0.01, 0.0])
    u, info = filt.step(x, snap(), u_nom)
    sel = int(info.selected)
    assert bool(np.any(info.safe)) == expect_safe, info.H
    assert not bool(info.qp_feasible)
    assert int(info.status) == Status.QP_INFEASIBLE
    # independent check that the selected constraint cannot be met in the box
    a = info.grad_H[sel, 2:4]
    b = -float(filt.params.alphas[sel]) * info.H[sel] - info.grad_H[sel, 0:2] @ x[2:4]
    assert np.sum(np.abs(a)) * tiny < b
    np.testing.assert_array_equal(u, np.clip(info.u_policy[sel], -tiny, tiny))


@pytest.mark.parametrize("fallback", [None, [0.2, -0.3]])
def test_nonfinite_state_and_snapshot_give_fallback(restore_params, fallback):
    filt = restore_params
    if fallback is not None:
        filt.params = filt.params._replace(fallback_u=jnp.asarray(fallback, float))
    expected = np.asarray(filt.params.fallback_u)
    u_nom = np.array([0.3, 0.1])
    for bad in (np.nan, np.inf):
        u, info = filt.step(np.array([-3.0, bad, 1.0, 0.0]), snap(), u_nom)
        assert int(info.status) == Status.NONFINITE_STATE
        np.testing.assert_array_equal(u, expected)
        u, info = filt.step(np.array([-3.0, 0.0, 1.0, 0.0]), snap([[0.0, bad, 0, 0, 0, 0, 1.0]]), u_nom)
        assert int(info.status) == Status.NONFINITE_SNAPSHOT
        np.testing.assert_array_equal(u, expected)
        u, info = filt.step(np.array([-3.0, 0.0, 1.0, 0.0]), snap(friction=bad), u_nom)
        assert int(info.status) == Status.NONFINITE_SNAPSHOT
        np.testing.assert_array_equal(u, expected)
    # a non-finite state takes precedence over a non-finite snapshot
    u, info = filt.step(np.array([np.nan, 0.0, 1.0, 0.0]), snap([[np.nan, 0, 0, 0, 0, 0, 1.0]]), u_nom)
    assert int(info.status) == Status.NONFINITE_STATE


def test_nonfinite_nominal(di_filter):
    lo, hi = np.asarray(di_filter.params.u_min), np.asarray(di_filter.params.u_max)
    for x in (np.array([-6.0, 0.0, 0.5, 0.0]), np.array([-2.5, 0.2, 1.0, 0.0])):
        for bad in (np.array([np.nan, 0.1]), np.array([0.1, -np.inf])):
            u, info = di_filter.step(x, snap(), bad)
            assert int(info.status) == Status.NONFINITE_NOMINAL
            assert np.all(np.isfinite(u)) and np.all(u >= lo) and np.all(u <= hi)
            sel = int(info.selected)
            np.testing.assert_array_equal(info.u_nom, info.u_policy[sel])   # policy control used as nominal
            assert np.all(np.isfinite(info.H)) and np.all(np.isfinite(info.grad_H))
            assert np.all(np.isfinite(info.LgH)) and np.all(np.isfinite(info.LfH))


# ---------------------------------------------------------------- QP backends
@pytest.fixture(scope="module")
def backend_filters(di_config_path):
    with warnings.catch_warnings():
        warnings.simplefilter("ignore", DeprecationWarning)
        return {"osqp": load_filter(di_config_path, overrides={"qp_backend": "osqp"}),
                "daqp": load_filter(di_config_path, overrides={"qp_backend": "qpsolvers", "qp_solver": "daqp"})}


@pytest.mark.parametrize("backend", ["osqp", "daqp"])
def test_backends_agree_with_closed_form(di_shipped, backend_filters, backend):
    di_filter = di_shipped
    other = backend_filters[backend]
    s = snap()
    n_active = 0
    for x in near_states():
        u_nom = PLANNER.command(x)
        u_cf, info_cf = di_filter.step(x, s, u_nom)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            u_b, info_b = other.step(x, s, u_nom)
        assert int(info_b.status) == int(info_cf.status), x
        assert int(info_b.selected) == int(info_cf.selected)
        np.testing.assert_allclose(u_b, u_cf, atol=1e-5, rtol=0, err_msg=str(x))
        n_active += int(float(info_cf.intervention) > 1e-3 and int(info_cf.status) == Status.OK)
    assert n_active >= 5


# ---------------------------------------------------------------- no recompilation
def test_params_and_obstacle_count_do_not_recompile(restore_params):
    filt = restore_params
    x, u_nom = np.array([-3.0, 0.2, 1.0, 0.0]), np.array([0.5, 0.0])
    _, info0 = filt.step(x, snap(), u_nom)
    size = filt._pure._cache_size()
    assert size >= 1
    cp = filt.params.constraints
    r0 = float(cp.robot_radius)
    filt.params = filt.params._replace(constraints=cp._replace(robot_radius=jnp.asarray(r0 + 0.25)))
    _, info1 = filt.step(x, snap(), u_nom)
    # every constraint here is the obstacle, so H shifts by exactly the radius change
    np.testing.assert_allclose(info1.H, info0.H - 0.25, atol=1e-12, rtol=0)
    obstacle_sets = (None, np.zeros((0, 7)), OBSTACLE, [[2.0 * i, 4.0, 0, 0.1, -0.1, 0, 0.5] for i in range(5)])
    for obs in obstacle_sets:
        filt.step(x, snap(obs), u_nom)
    assert filt._pure._cache_size() == size


# ---------------------------------------------------------------- gradient modes
def test_lie_mode_matches_full_gradient(di_filter, di_config_path):
    """The default 'lie' mode (m + 1 tangents) gives g^T grad H and grad H . f + dH/dt of the full
    forward gradient, and the same command, also with a moving obstacle (dH/dt != 0)."""
    lie = load_filter(di_config_path, overrides={"cbf_condition": "continuous"})
    assert lie.spec.gradient == "lie" and di_filter.spec.gradient == "forward"
    moving = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0], [3.0, -4.0, 0.0, -0.2, 0.7, 0.0, 0.8]])
    s = make_snapshot(moving, 1.0, lie.spec.max_obstacles)
    g = np.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]])
    checked_dt = 0
    for x in near_states():
        u_nom = PLANNER.command(x)
        u_l, info_l = lie.step(x, s, u_nom)
        u_f, info_f = di_filter.step(x, s, u_nom)
        f = np.array([x[2], x[3], 0.0, 0.0])
        np.testing.assert_allclose(info_l.H, info_f.H, atol=1e-12, rtol=0)
        np.testing.assert_allclose(info_l.LgH, info_f.grad_H @ g, atol=1e-9, rtol=0)
        np.testing.assert_allclose(info_l.LfH, info_f.LfH, atol=1e-9, rtol=0)
        np.testing.assert_allclose(info_f.LgH, info_f.grad_H @ g, atol=1e-12, rtol=0)
        dHdt = info_f.LfH - info_f.grad_H @ f
        checked_dt += int(np.any(np.abs(dHdt) > 1e-6))
        np.testing.assert_allclose(u_l, u_f, atol=1e-9, rtol=0)
        assert np.all(np.isnan(info_l.grad_H))
    assert checked_dt > 0                     # the moving obstacle made dH/dt matter somewhere
