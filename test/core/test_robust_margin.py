"""The robust margin (constraints.error_margin): obstacle terms lowered by e_x + e_o + e_v t, half-planes by e_x.

References are NumPy from the equations; the hand-worked case shows a certificate that the exact filter
gives and the truth breaks, and that the robust one refuses (and gives where the truth holds).
"""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core import constraints
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status

E_X, E_O, E_V = 0.05, 0.1, 0.1


def numpy_h(p, t, obstacles, halfplanes, robot_radius, ex, eo, ev, map_exact=False):
    """h(p, t) from eq. 6 with the margin, obstacles at constant velocity (no walls); map_exact: a row with
    zero velocity is lowered by ex only."""
    vals = []
    for o in obstacles:
        c = o[:2] + t * o[3:5]
        static = not np.any(o[3:6] != 0)
        vals.append(np.hypot(*(p - c)) - o[6] - robot_radius - (ex if (map_exact and static) else ex + eo + ev * t))
    for hp in halfplanes:
        n = hp[:2] / np.linalg.norm(hp[:3])
        vals.append(n @ p - hp[3] / np.linalg.norm(hp[:3]) - robot_radius - ex)
    return min(vals)


@pytest.mark.parametrize("map_exact", [False, True])
def test_h_and_h_on_samples_match_numpy_with_the_margin(map_exact):
    """With map_obstacles_exact the third row (a pillar: zero velocity) is lowered by e_x only."""
    rng = np.random.default_rng(3)
    obstacles = np.array([[1.0, 2.0, 0, 0.5, -0.3, 0, 0.7], [-2.0, 0.5, 0, 0.0, 0.4, 0, 1.2],
                          [0.5, -1.0, 0, 0.0, 0.0, 0, 0.9]])
    halfplanes = [[0.0, 1.0, 0.0, -4.0], [0.0, -2.0, 0.0, -8.0]]
    cp = constraints.make_constraint_params(4, 0.3, halfplanes, position_error_bound=E_X,
                                            obstacle_position_error_bound=E_O, obstacle_velocity_error_bound=E_V,
                                            map_obstacles_exact=map_exact)
    snap = make_snapshot(obstacles, 1.0, max_obstacles=4)
    X = rng.uniform(-5, 5, (6, 3, 4))
    ts = np.linspace(0.0, 2.5, 6)
    got = np.asarray(constraints.h_on_samples(jnp.asarray(X), jnp.asarray(ts), snap, cp, (0, 1)))
    for s in range(6):
        for b in range(3):
            ref = numpy_h(X[s, b, :2], ts[s], obstacles, np.asarray(halfplanes), 0.3, E_X, E_O, E_V, map_exact)
            assert got[s, b] == pytest.approx(ref, abs=1e-12)
            one = float(constraints.h(jnp.asarray(X[s, b]), ts[s], snap, cp, (0, 1)))
            assert one == pytest.approx(ref, abs=1e-12)


def test_the_margins_time_derivative_against_finite_differences():
    """The custom tangent of h includes -e_v (the margin grows with the prediction time)."""
    obstacles = np.array([[3.0, 0.0, 0, -1.0, 0.0, 0, 1.0]])
    cp = constraints.make_constraint_params(4, 0.5, None, position_error_bound=E_X,
                                            obstacle_position_error_bound=E_O, obstacle_velocity_error_bound=E_V)
    snap = make_snapshot(obstacles, 1.0, max_obstacles=2)
    x, t = jnp.asarray([0.0, 0.4, 0.3, 0.1]), 0.7

    def f(t_):
        return constraints.h(x, t_, snap, cp, (0, 1))

    _, dt_ = jax.jvp(f, (jnp.asarray(t),), (jnp.asarray(1.0),))
    eps = 1e-6
    fd = (numpy_h(np.asarray(x[:2]), t + eps, obstacles, [], 0.5, E_X, E_O, E_V)
          - numpy_h(np.asarray(x[:2]), t - eps, obstacles, [], 0.5, E_X, E_O, E_V)) / (2 * eps)
    assert float(dt_) == pytest.approx(fd, abs=1e-7)
    assert fd < 0


@pytest.mark.parametrize("key", ["position_error_bound", "obstacle_position_error_bound",
                                 "obstacle_velocity_error_bound", "friction_error_bound", "friction_floor"])
def test_a_negative_or_nonfinite_bound_is_refused_by_name(di_config_path, key):
    for bad in (-0.1, float("nan")):
        with pytest.raises(ConfigError, match=key):
            load_filter(di_config_path, overrides={key: bad})


@pytest.fixture(scope="module")
def robust_di(di_config_path):
    return load_filter(di_config_path, overrides={"position_error_bound": E_X, "obstacle_position_error_bound": E_O,
                                                  "obstacle_velocity_error_bound": E_V})


@pytest.mark.parametrize("gap", [0.3, 0.7])
def test_hand_worked_case_the_exact_certificate_fails_the_robust_one_holds(di_shipped, robust_di, gap):
    """A robot estimated at rest ``gap`` beyond contact with an obstacle reported at rest; the truth is as
    bad as the bounds allow: the robot E_X closer, the obstacle E_O closer and moving at E_V toward it.
    Under pi_stop (the robot stays at rest) the true clearance is gap - E_X - E_O - E_V t.

    gap 0.3: the exact filter certifies pi_stop (H_T = 0.3), the truth collides at t = 1.5 s < T = 5 s;
    the robust H_T = 0.3 - 0.15 - 0.5 = -0.35 refuses it. gap 0.7: robust H_T = 0.05 > 0 certifies, and the
    truth's minimum clearance over the horizon is exactly that 0.05 m (the bound is tight)."""
    T = di_shipped.spec.horizon_steps * di_shipped.spec.dt
    r, R = 1.0, float(di_shipped.params.constraints.robot_radius)
    x_est = np.array([-(r + R + gap), 0.0, 0.0, 0.0])
    snap = make_snapshot([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, r]], 1.0, max_obstacles=8)
    stop = list(di_shipped.policy_names).index("stop")
    # the truth under pi_stop, in NumPy: robot at rest at x_est + E_X, obstacle from -E_O at speed -E_V
    ts = np.arange(0, di_shipped.spec.horizon_steps + 1) * di_shipped.spec.dt
    true_clearance = (-(x_est[0] + E_X)) - E_O - E_V * ts - (r + R)
    truth_collides = bool(np.min(true_clearance) < 0)
    _, info = di_shipped.step(x_est, snap, np.zeros(2))
    _, rob = robust_di.step(x_est, snap, np.zeros(2))
    assert float(info.H[stop]) == pytest.approx(gap, abs=1e-12)
    assert float(rob.H[stop]) == pytest.approx(gap - E_X - E_O - E_V * T, abs=1e-12)
    assert float(rob.H[stop]) == pytest.approx(np.min(true_clearance), abs=1e-12)
    if gap == 0.3:
        assert truth_collides and bool(info.safe[stop]) and not bool(rob.safe[stop])
    else:
        assert not truth_collides and bool(rob.safe[stop])
    assert int(rob.status) in (Status.OK, Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE)


def test_without_bounds_the_constraint_params_carry_no_margin():
    cp = constraints.make_constraint_params(4, 0.3, map_obstacles_exact=True)
    assert cp.error_bound is None and constraints.error_margin(1.0, cp, np.zeros((2, 7))) == (0.0, 0.0)


@pytest.mark.parametrize("map_exact", [False, True])
def test_the_time_derivative_of_a_map_obstacle_term(map_exact):
    """The active term is a pillar (zero velocity): its margin grows with t (tangent -e_v) unless map
    obstacles are exact (tangent 0); finite differences of h as the reference."""
    obstacles = np.array([[2.0, 0.0, 0, 0.0, 0.0, 0, 1.0], [30.0, 0.0, 0, -1.0, 0.0, 0, 1.0]])
    cp = constraints.make_constraint_params(4, 0.5, None, position_error_bound=E_X,
                                            obstacle_position_error_bound=E_O, obstacle_velocity_error_bound=E_V,
                                            map_obstacles_exact=map_exact)
    snap = make_snapshot(obstacles, 1.0, max_obstacles=2)
    x, t = jnp.asarray([0.0, 0.4, 0.3, 0.1]), 0.7

    def f(t_):
        return constraints.h(x, t_, snap, cp, (0, 1))

    _, dt_ = jax.jvp(f, (jnp.asarray(t),), (jnp.asarray(1.0),))
    fd = (float(f(t + 1e-6)) - float(f(t - 1e-6))) / 2e-6
    assert float(dt_) == pytest.approx(fd, abs=1e-6)
    assert float(dt_) == pytest.approx(0.0 if map_exact else -E_V, abs=1e-9)


def test_map_obstacles_exact_must_be_a_flag():
    with pytest.raises(ValueError, match="map_obstacles_exact"):
        constraints.make_constraint_params(4, 0.3, position_error_bound=0.1, map_obstacles_exact=1.0)


def test_the_friction_margin_plans_with_the_lowered_estimate(tmp_path):
    """friction_error_bound e with floor f: the rollouts use max(mu - e, f). The highway filter given mu with
    the margin has exactly the H_T of the exact filter given max(mu - e, f): (mu 0.6, e 0.35) ~ mu 0.25;
    (mu 0.3, e 0.35, floor 0.1) ~ mu 0.1; and the H_T differ between mu 0.6 and 0.25 (friction matters here)."""
    exact = load_filter("config/highway.yaml")
    robust = load_filter("config/highway.yaml", overrides={"friction_error_bound": 0.35, "friction_floor": 0.1})
    x = np.array([60.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    obstacles = [[81.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]]
    u_nom = np.zeros(2)

    def H(filt, mu):
        return np.asarray(filt.step(x, make_snapshot(obstacles, mu, exact.spec.max_obstacles), u_nom)[1].H)

    np.testing.assert_array_equal(H(robust, 0.6), H(exact, 0.25))
    np.testing.assert_array_equal(H(robust, 0.3), H(exact, 0.1))
    assert np.max(np.abs(H(exact, 0.6) - H(exact, 0.25))) > 0.1
