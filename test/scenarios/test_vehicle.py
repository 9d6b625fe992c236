"""Highway vehicle model (plcbf_ros/models/vehicle.py): Fiala tire, friction-limited braking, straight
running, autodiff vs finite differences, low-speed behaviour, slip angles (paper eqs. 22-25)."""
import math
import sys
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.models import Env
from plcbf_ros.models.vehicle import (VehicleParams, fiala_from_tan, fiala_lateral_force, slip_angles,
                                    tire_forces, vehicle)
from plcbf_ros.scenarios.highway import HighwayWorld

sys.path.insert(0, str(Path(__file__).resolve().parents[1] / "core"))
import highway_reference as REF  # noqa: E402  (the NumPy reference of eqs. 23-25; imports nothing of plcbf_ros)

P = VehicleParams()
MODEL = vehicle()
F = jax.jit(lambda x, mu: MODEL.f(x, Env(mu=mu)))
CASES = [(80000.0, 9000.0), (100000.0, 3000.0), (80000.0, 12262.5)]     # (Cc, Fy_max)


def _fiala_paper(alpha, Cc, Fm):
    """Eq. 24 written directly in alpha with alpha_sl = atan(3 Fy_max / Cc) (independent of the library)."""
    a_sl = math.atan(3.0 * Fm / Cc)
    t = np.tan(alpha)
    inner = -Cc * t + Cc ** 2 / (3 * Fm) * np.abs(t) * t - Cc ** 3 / (27 * Fm ** 2) * t ** 3
    return np.where(np.abs(alpha) < a_sl, inner, -Fm * np.sign(alpha))


def _no_road(**kw):
    return HighwayWorld(obstacles=np.zeros((0, 7)), **kw)


# -- (0) f(x), g(x) against the independent NumPy equations ------------------------------------
@pytest.mark.parametrize("mu", [1.0, 0.6, 0.25])
def test_f_and_g_match_the_numpy_equations_on_slipping_yawing_states(mu):
    """x' = f(x) + g(x) u of eqs. 23-25 (test/core/highway_reference.py, written in the slip angle) on random
    states that slip (|beta| up to 60 deg) and yaw (|r| up to 2.5 rad/s) in both directions, with steering
    and drive/brake torque of both signs: every component of f to 1e-12 relative, g exactly."""
    rng = np.random.default_rng(2026)
    n = 200
    X = np.column_stack([rng.uniform(-50, 150, n), rng.uniform(-8, 8, n), rng.uniform(-np.pi, np.pi, n),
                         rng.uniform(-2.5, 2.5, n), rng.uniform(-1.05, 1.05, n), rng.uniform(0.3, 20.0, n),
                         rng.uniform(-1, 1, n) * P.delta_max, rng.uniform(-1, 1, n) * P.tau_max])
    assert np.sum(np.abs(X[:, 4]) > 0.3) > n / 2 and np.sum(np.abs(X[:, 3]) > 1.0) > n / 2
    lib = np.asarray(jax.vmap(lambda x: MODEL.f(x, Env(mu=mu)))(jnp.asarray(X)))
    ref = REF.drift(X, mu)
    np.testing.assert_allclose(lib, ref, rtol=1e-12, atol=1e-9)
    assert np.all(np.abs(ref[:, 3]) > 0) and np.ptp(ref[:, 3]) > 1.0             # the yaw equation is exercised
    np.testing.assert_array_equal(np.asarray(MODEL.g(jnp.asarray(X[0]), Env(mu=mu))), REF.INPUT_MATRIX)


# -- (1) Fiala tire ------------------------------------------------------------------------
@pytest.mark.parametrize("Cc,Fm", CASES)
def test_fiala_shape(Cc, Fm):
    a = np.linspace(-1.4, 1.4, 2801)                         # +-80 deg
    Fy = np.asarray(fiala_lateral_force(jnp.asarray(a), Cc, Fm))
    np.testing.assert_allclose(np.asarray(fiala_lateral_force(jnp.asarray(-a), Cc, Fm)), -Fy, rtol=0, atol=1e-9 * Fm)
    np.testing.assert_allclose(Fy, _fiala_paper(a, Cc, Fm), rtol=1e-12, atol=1e-9 * Fm)
    assert np.all(np.abs(Fy) <= Fm * (1 + 1e-12))
    a_sl = math.atan(3.0 * Fm / Cc)
    beyond = np.abs(a) > a_sl * (1 + 1e-9)
    assert beyond.any()
    assert np.array_equal(Fy[beyond], -Fm * np.sign(a[beyond]))      # exactly saturated
    # continuity at alpha_sl (both sides)
    for s in (1.0, -1.0):
        lo = float(fiala_lateral_force(s * a_sl * (1 - 1e-9), Cc, Fm))
        hi = float(fiala_lateral_force(s * a_sl * (1 + 1e-9), Cc, Fm))
        assert abs(lo - hi) <= 1e-6 * Fm, (lo, hi)
        assert hi == -s * Fm
    # cornering stiffness: dFy/dalpha = -Cc at 0 (central difference and autodiff)
    h = 1e-7
    slope = (float(fiala_lateral_force(h, Cc, Fm)) - float(fiala_lateral_force(-h, Cc, Fm))) / (2 * h)
    assert slope == pytest.approx(-Cc, rel=1e-5)
    assert float(jax.grad(lambda al: fiala_lateral_force(al, Cc, Fm))(0.0)) == pytest.approx(-Cc, rel=1e-9)


@pytest.mark.parametrize("Cc,Fm", CASES)
def test_fiala_from_tan_matches_alpha_form(Cc, Fm):
    a = np.linspace(-math.radians(80), math.radians(80), 1601)
    np.testing.assert_allclose(np.asarray(fiala_from_tan(jnp.tan(jnp.asarray(a)), Cc, Fm)),
                               np.asarray(fiala_lateral_force(jnp.asarray(a), Cc, Fm)), rtol=1e-12, atol=1e-9)


# -- (2) friction-limited braking ------------------------------------------------------------
def _brake_decel(mu):
    x = jnp.array([0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, -P.tau_max])
    return -float(F(x, mu)[5])


def test_max_braking_deceleration_eq25():
    Fzr = P.m * P.g * P.a / (P.a + P.b)
    dec = {}
    for mu in (1.0, 0.5, 0.25):
        expected = mu * Fzr / P.m * math.tanh(P.tau_max / (P.r_w * mu * Fzr))
        dec[mu] = _brake_decel(mu)
        assert dec[mu] == pytest.approx(expected, rel=1e-12), mu
    assert dec[1.0] == pytest.approx(3.59, abs=0.01)       # highway.py docstring figures
    assert dec[0.25] == pytest.approx(1.23, abs=0.01)
    # friction-limited: the deceleration scales with mu (up to the tanh factor, ~1 on ice)
    ratio = dec[0.25] / dec[0.5]
    th = math.tanh(P.tau_max / (P.r_w * 0.25 * Fzr)) / math.tanh(P.tau_max / (P.r_w * 0.5 * Fzr))
    assert ratio == pytest.approx(0.5 * th, rel=1e-12)
    assert 0.5 <= ratio < 0.53
    assert dec[0.25] < dec[0.5] < dec[1.0]


# -- (3) straight running --------------------------------------------------------------------
def test_straight_run_stays_straight():
    w = _no_road()
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0])
    for _ in range(200):
        x = w.step(x, np.zeros(2))
    assert np.all(np.abs(x[[1, 2, 3, 4, 6, 7]]) < 1e-12), x
    assert x[5] == pytest.approx(10.0, abs=1e-12)
    assert x[0] == pytest.approx(10.0 * 200 * w.dt, rel=1e-12)


def test_world_step_is_rk4_over_its_own_dt_and_shared_between_worlds():
    """The world's true dynamics: one RK4 step of eqs. 23-25 over the world's dt with the command held
    (the NumPy reference, test/core/highway_reference.py), on ice and on dry asphalt, for two control
    periods. Worlds with the same dt share one jitted step (one trace and compilation per process);
    a world with another dt gets its own."""
    x = np.array([72.0, 0.4, 0.05, 0.3, -0.1, 9.0, 0.04, -1500.0])      # on the ice patch, slipping, braking
    u = np.array([0.2, -3000.0])
    for dt in (0.05, 0.1, 0.05):
        w = _no_road(dt=dt)
        for xk in (x, x + np.array([-40.0, 0, 0, 0, 0, 0, 0, 0])):        # ice (mu 0.25), dry (mu 1)
            mu = w.true_friction(xk)
            np.testing.assert_allclose(w.step(xk, u), REF.integrate(xk, u, mu, dt, "rk4"), rtol=1e-11, atol=1e-9)
    assert {_no_road(dt=0.05).true_friction(x), _no_road(dt=0.05).true_friction(x - [40.0, 0, 0, 0, 0, 0, 0, 0])} \
        == {0.25, 1.0}
    assert _no_road()._step is HighwayWorld()._step is not _no_road(dt=0.1)._step


# -- (4) autodiff Jacobian vs finite differences ---------------------------------------------
def _random_states(rng, n):
    out = []
    while len(out) < n:
        mu = [1.0, 0.25][len(out) % 2]
        x = np.array([rng.uniform(-10, 100), rng.uniform(-5, 5), rng.uniform(-0.3, 0.3), rng.uniform(-0.3, 0.3),
                      rng.uniform(-0.1, 0.1), rng.uniform(3, 15), rng.uniform(-1, 1) * P.delta_max,
                      rng.uniform(-1, 1) * P.tau_max])
        # away from the saturation kink of both tires
        r, beta, V, delta = x[3], x[4], x[5], x[6]
        Vs = 0.5 * (V + math.sqrt(V * V + 4 * P.v0 ** 2))
        q_f = (Vs * math.sin(beta) + P.a * r) / (Vs * math.cos(beta))
        q_r = (Vs * math.sin(beta) - P.b * r) / (Vs * math.cos(beta))
        t_f = (q_f - math.tan(delta)) / (1 + q_f * math.tan(delta))
        Fxr = float(tire_forces(jnp.asarray(x), mu, P)[1])
        Fm_r = math.sqrt((mu * P.Fz_r) ** 2 - P.gamma * Fxr ** 2)
        kinks = ((t_f, 3 * mu * P.Fz_f / P.Cc_f), (q_r, 3 * Fm_r / P.Cc_r))
        if all(abs(abs(t) - k) > 0.01 * k for t, k in kinks):
            out.append((x, mu))
    return out


def test_jacobian_matches_finite_differences():
    rng = np.random.default_rng(7)
    jac = jax.jit(jax.jacfwd(lambda x, mu: MODEL.f(x, Env(mu=mu))))
    for x, mu in _random_states(rng, 8):
        J = np.asarray(jac(jnp.asarray(x), mu))
        Jfd = np.zeros((8, 8))
        for j in range(8):
            h = 1e-6 * max(1.0, abs(x[j]))
            e = np.zeros(8)
            e[j] = h
            Jfd[:, j] = (np.asarray(F(jnp.asarray(x + e), mu)) - np.asarray(F(jnp.asarray(x - e), mu))) / (2 * h)
        assert np.all(np.isfinite(J))
        scale = np.abs(J) + 1e-3 * np.max(np.abs(J), axis=1, keepdims=True) + 1e-12
        err = np.abs(J - Jfd) / scale
        assert err.max() < 1e-5, (x, mu, np.unravel_index(err.argmax(), err.shape), err.max())


# -- (5) low speed and actuator limits -------------------------------------------------------
@pytest.mark.parametrize("V", [0.0, 1e-6])
def test_f_finite_at_standstill(V):
    jac = jax.jacfwd(lambda x: MODEL.f(x, Env(mu=jnp.asarray(0.25))))
    for beta, r, delta, tau in [(0, 0, 0, 0), (0.1, 0.2, 0.3, -4000.0), (-0.2, -1.0, -0.3, 4000.0)]:
        x = jnp.array([0.0, 0.0, 0.0, r, beta, V, delta, tau])
        assert np.all(np.isfinite(np.asarray(F(x, 0.25)))), x
        assert np.all(np.isfinite(np.asarray(jac(x)))), x


def _brake_run(mu=0.25, V0=3.0, steps=200):
    w = _no_road(mu_dry=mu)
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, V0, 0.0, 0.0])
    xs = [x]
    for _ in range(steps):                                 # 10 s: stops after ~2.7 s on ice
        x = w.step(x, w.brake(x))
        xs.append(x)
    return np.array(xs)


def test_braking_car_comes_to_rest_with_nonnegative_speed():
    xs = _brake_run()
    assert np.all(xs[:, 5] >= 0.0)
    assert xs[-1, 5] == 0.0
    k_stop = int(np.argmax(xs[:, 5] == 0.0))
    assert 0 < k_stop < 100
    assert np.all(xs[k_stop:, 5] == 0.0)
    assert np.all(np.diff(xs[:k_stop + 1, 5]) < 0)       # monotone deceleration to rest
    assert np.all(np.abs(xs[:, [1, 2, 3, 4]]) < 1e-12)    # straight braking stays straight


def test_stopped_car_does_not_reverse():
    """Regression: RK stages saw V < 0 at standstill under braking torque and px crept back
    1.5-4.5 mm per step (the kinematics now use max(V, 0))."""
    for mu in (0.25, 1.0):
        xs = _brake_run(mu=mu)
        assert np.all(np.diff(xs[:, 0]) >= 0.0), (mu, np.diff(xs[:, 0]).min())


def test_actuator_states_saturate():
    w = _no_road()
    x = np.array([0.0, 0.0, 0.0, 0.0, 0.0, 2.0, 0.0, 0.0])
    for _ in range(40):                                    # 2 s at the rate limits: 20 deg needs 0.4 s, 4000 Nm 0.5 s
        x = w.step(x, np.array([1e3, 1e6]))               # beyond the box: step clips to the rate limits
    assert x[6] == P.delta_max and x[7] == P.tau_max
    for _ in range(40):
        x = w.step(x, np.array([-P.delta_rate_max, -P.tau_rate_max]))
    assert x[6] == -P.delta_max and x[7] == -P.tau_max
    # one step at the rate limit moves delta by exactly rate * dt
    y = w.step(np.array([0.0, 0.0, 0.0, 0.0, 0.0, 10.0, 0.0, 0.0]), np.array([P.delta_rate_max, P.tau_rate_max]))
    assert y[6] == pytest.approx(P.delta_rate_max * w.dt, rel=1e-12)
    assert y[7] == pytest.approx(P.tau_rate_max * w.dt, rel=1e-12)


# -- (6) slip angles -------------------------------------------------------------------------
def test_slip_angles_match_paper_for_high_speed():
    """Paper: alpha_f = atan((V sin b + a r) / (V cos b)) - d, alpha_r = atan((V sin b - b r) / (V cos b)).
    The model uses V_s = (V + sqrt(V^2 + 4 v0^2)) / 2 instead of V (finite at V = 0); V_s / V - 1 ~ v0^2 / V^2,
    i.e. 0.25 % at 10 m/s but 1.5 % at 4 m/s."""
    rng = np.random.default_rng(3)
    for V in (10.0, 12.0, 15.0, 20.0):
        for _ in range(20):
            r, beta, delta = rng.uniform(-0.5, 0.5), rng.uniform(-0.2, 0.2), rng.uniform(-1, 1) * P.delta_max
            x = jnp.array([0.0, 0.0, 0.0, r, beta, V, delta, 0.0])
            af, ar = (float(v) for v in slip_angles(x, P))
            af_p = math.atan((V * math.sin(beta) + P.a * r) / (V * math.cos(beta))) - delta
            ar_p = math.atan((V * math.sin(beta) - P.b * r) / (V * math.cos(beta)))
            # V only enters through the yaw-rate term a r / (V cos b) (atan is 1-Lipschitz): 0.3 % of it
            assert abs(af - af_p) <= 3e-3 * abs(P.a * r / (V * math.cos(beta))) + 1e-14, (V, r, beta, delta)
            assert abs(ar - ar_p) <= 3e-3 * abs(P.b * r / (V * math.cos(beta))) + 1e-14, (V, r, beta, delta)
            if r * beta > 0:                           # no cancellation: relative to the slip angle itself
                assert abs(af - af_p) <= 3e-3 * abs(af_p + delta)
    # the regularisation: V_s / V - 1 <= (v0 / V)^2 for all V > 0, and the slip angles are exact when r = 0
    for V in (0.5, 1.0, 4.0, 10.0, 20.0):
        Vs = 0.5 * (V + math.sqrt(V * V + 4 * P.v0 ** 2))
        assert 0 < Vs / V - 1 <= (P.v0 / V) ** 2
        x = jnp.array([0.0, 0.0, 0.0, 0.0, 0.1, V, 0.05, 0.0])
        af, ar = (float(v) for v in slip_angles(x, P))
        assert af == pytest.approx(0.1 - 0.05, abs=1e-14) and ar == pytest.approx(0.1, abs=1e-14)
    # at standstill the slip angles are finite (V_s = v0)
    assert np.all(np.isfinite(np.asarray(slip_angles(jnp.array([0, 0, 0, 1.0, 0.2, 0.0, 0.1, 0.0]), P))))
