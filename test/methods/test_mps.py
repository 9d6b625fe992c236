"""Model Predictive Shielding (methods/mps.py) on the double integrator, against a NumPy rollout.

The reference below is written from the equations only (p' = v, v' = u, |u_i| <= a_max, the stop
policy -a_max clip(v / v_eps, -1, 1), inputs held over each control period, the config's
integrator) and reads its constants straight from the YAML files, not from the library. The MPS
candidate holds the (clipped) nominal command for one period and runs the backup after; its value
is the min of h over samples 0 .. N + 1. The backup from now is valued over samples 0 .. N.
"""

import numpy as np
import pytest

from plcbf_ros.precision import enable_x64

enable_x64()

from plcbf_ros.config import ConfigError, load_filter  # noqa: E402
from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.core.status import Status  # noqa: E402

from di_reference import A_MAX, CONFIG, DT, box, pi_stop, random_inputs, switched_value  # noqa: E402
FALLBACK = [0.25, -0.125]          # non-zero, so the non-finite-state rule is visible


def mps_reference(x, u_nom, obstacles):
    """(command, reported H, nominal applied) of MPS from the definition."""
    H_cand = switched_value(x, u_nom, 1, obstacles)
    if H_cand > 0:
        return box(u_nom), H_cand, True
    return box(pi_stop(x)), switched_value(x, u_nom, 0, obstacles), False


# ------------------------------------------------------------------------ fixtures
@pytest.fixture(scope="module")
def mps():
    return load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "fallback_command": FALLBACK})


def snap(obstacles, filt):
    return make_snapshot(np.asarray(obstacles, float).reshape(-1, 7), 1.0, filt.spec.max_obstacles)


OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])     # at the origin, radius 1
V0 = 1.0
U_NOM = np.array([0.5, 0.0])                                   # full throttle toward the obstacle


def _on_axis(px):
    return np.array([px, 0.0, V0, 0.0])


def _gap_px():
    """px on the x axis where the backup from now clears the obstacle by about as much as the
    nominal-then-backup candidate misses it (both values are -px - const on the axis)."""
    H_b = switched_value(_on_axis(-10.0), U_NOM, 0, OBSTACLE)
    H_c = switched_value(_on_axis(-10.0), U_NOM, 1, OBSTACLE)
    return -10.0 + 0.5 * (H_b + H_c)


# ------------------------------------------------------------------------ 1. keep / switch
def test_reference_is_linear_in_the_offset_on_axis():
    """Sanity of the reference itself: on the axis both values shift one for one with px, and the
    candidate's extra nominal period costs about dt (v0 + a_max dt / 2) + the longer stop."""
    for s in (0, 1):
        a = switched_value(_on_axis(-10.0), U_NOM, s, OBSTACLE)
        b = switched_value(_on_axis(-9.0), U_NOM, s, OBSTACLE)
        assert a - b == pytest.approx(1.0, abs=1e-9)
    H_b = switched_value(_on_axis(-10.0), U_NOM, 0, OBSTACLE)
    H_c = switched_value(_on_axis(-10.0), U_NOM, 1, OBSTACLE)
    v1 = V0 + A_MAX * DT
    # hold phase distance plus the extra stopping distance (v1^2 - v0^2) / (2 a_max), to O(v_eps dt)
    assert H_b - H_c == pytest.approx(DT * (V0 + v1) / 2 + (v1 ** 2 - V0 ** 2) / (2 * A_MAX), abs=5e-3)


def test_far_away_keeps_nominal(mps):
    x = _on_axis(-10.0)
    u, info = mps.step(x, snap(OBSTACLE, mps), U_NOM)
    H_cand = switched_value(x, U_NOM, 1, OBSTACLE)
    assert H_cand > 1.0
    np.testing.assert_array_equal(u, U_NOM)
    assert np.asarray(info.H).shape == (1,)
    assert float(info.H[0]) == pytest.approx(H_cand, abs=1e-8)
    assert int(info.status) == Status.OK
    np.testing.assert_allclose(info.u_policy[0], pi_stop(x), atol=1e-12)


def test_candidate_hits_but_backup_from_now_does_not_switches_to_backup(mps):
    x = _on_axis(_gap_px())
    H_b = switched_value(x, U_NOM, 0, OBSTACLE)
    H_c = switched_value(x, U_NOM, 1, OBSTACLE)
    assert H_b > 0.02 and H_c < -0.02           # the intended case, with margin
    u, info = mps.step(x, snap(OBSTACLE, mps), U_NOM)
    np.testing.assert_allclose(u, pi_stop(x), atol=1e-12)
    np.testing.assert_allclose(u, [-A_MAX, 0.0], atol=1e-12)   # v0 > v_eps: full braking
    assert float(info.H[0]) == pytest.approx(H_b, abs=1e-8)
    assert int(info.status) == Status.OK


def test_both_hit_reports_no_safe_policy(mps):
    x = _on_axis(_gap_px() + 0.3)
    H_b = switched_value(x, U_NOM, 0, OBSTACLE)
    assert H_b < -0.1 and switched_value(x, U_NOM, 1, OBSTACLE) < H_b
    u, info = mps.step(x, snap(OBSTACLE, mps), U_NOM)
    assert np.all(np.isfinite(u))
    np.testing.assert_allclose(u, pi_stop(x), atol=1e-12)
    assert float(info.H[0]) == pytest.approx(H_b, abs=1e-8)
    assert int(info.status) == Status.NO_SAFE_POLICY
    assert not bool(np.asarray(info.safe)[0])


def test_nominal_outside_box_is_clipped_in_candidate_and_command(mps):
    x = _on_axis(-10.0)
    u_nom = np.array([3.0, -2.0])
    u, info = mps.step(x, snap(OBSTACLE, mps), u_nom)
    np.testing.assert_array_equal(u, [A_MAX, -A_MAX])
    H_clipped = switched_value(x, u_nom, 1, OBSTACLE)      # the reference boxes the held input
    assert float(info.H[0]) == pytest.approx(H_clipped, abs=1e-8)


def _cases():
    """2-D states and moving obstacles (constant velocity) around the decision boundary."""
    rng = np.random.default_rng(1234)
    out = []
    for _ in range(12):
        x = np.array([rng.uniform(-6.0, -2.5), rng.uniform(-0.8, 0.8), rng.uniform(0.3, 1.5), rng.uniform(-0.4, 0.4)])
        obs = np.array([[0.0, rng.uniform(-0.5, 0.5), 0.0, rng.uniform(-0.3, 0.1), rng.uniform(-0.2, 0.2), 0.0, 0.8],
                        [rng.uniform(-1.0, 1.0), 3.0, 0.0, 0.0, -0.3, 0.0, 0.5]])
        u_nom = rng.uniform(-0.8, 0.8, size=2)
        out.append((x, u_nom, obs))
    # and some moved along x onto the switching band (candidate unsafe, backup from now safe)
    for x, u_nom, obs in out[:6]:
        x = _onto_switching_band(x, u_nom, obs)
        if x is not None:
            out.append((x, u_nom, obs))
    return out


def _onto_switching_band(x, u_nom, obs):
    """x shifted along the x axis (bisection) to where (H_backup + H_candidate) / 2 = 0, or None."""
    def mid(dx):
        xs = x + np.array([dx, 0.0, 0.0, 0.0])
        return 0.5 * (switched_value(xs, u_nom, 0, obs) + switched_value(xs, u_nom, 1, obs))

    lo, hi = -4.0, 4.0
    if not (mid(lo) > 0 > mid(hi)):
        return None
    for _ in range(40):
        c = 0.5 * (lo + hi)
        lo, hi = (c, hi) if mid(c) > 0 else (lo, c)
    xs = x + np.array([lo, 0.0, 0.0, 0.0])
    if not switched_value(xs, u_nom, 1, obs) < -1e-4 < 1e-4 < switched_value(xs, u_nom, 0, obs):
        return None
    return xs


def test_matches_reference_on_2d_moving_obstacles(mps):
    outcomes = set()
    for x, u_nom, obs in _cases():
        u_ref, H_ref, nominal = mps_reference(x, u_nom, obs)
        H_cand = switched_value(x, u_nom, 1, obs)
        if abs(H_cand) < 1e-6:
            continue                      # on the boundary: either branch is right
        u, info = mps.step(x, snap(obs, mps), u_nom)
        outcomes.add((nominal, H_ref > 0))
        np.testing.assert_allclose(u, u_ref, atol=1e-10)
        assert float(info.H[0]) == pytest.approx(H_ref, abs=1e-8)
        assert int(info.status) == (Status.OK if H_ref > 0 else Status.NO_SAFE_POLICY)
    # nominal kept; backup applied and safe; backup applied and not safe
    assert outcomes == {(True, True), (False, True), (False, False)}, outcomes


# ------------------------------------------------------------------------ 3. faults
def test_nonfinite_state_gives_fallback(mps):
    assert np.asarray(mps.params.fallback_u).tolist() == FALLBACK
    for bad in (np.nan, np.inf):
        x = np.array([-3.0, bad, 1.0, 0.0])
        u, info = mps.step(x, snap(OBSTACLE, mps), U_NOM)
        np.testing.assert_array_equal(u, FALLBACK)
        assert int(info.status) == Status.NONFINITE_STATE


def test_nonfinite_snapshot_gives_fallback(mps):
    obs = OBSTACLE.copy()
    obs[0, 6] = np.nan
    u, info = mps.step(_on_axis(-10.0), snap(obs, mps), U_NOM)
    np.testing.assert_array_equal(u, FALLBACK)
    assert int(info.status) == Status.NONFINITE_SNAPSHOT


def test_nonfinite_nominal_uses_backup_input(mps):
    x = np.array([-10.0, 0.3, 1.0, -0.05])            # far away: the nominal would be kept if finite
    for u_nom in ([np.nan, 0.0], [0.1, np.inf], [-np.inf, np.nan]):
        u, info = mps.step(x, snap(OBSTACLE, mps), np.array(u_nom))
        assert np.all(np.isfinite(u))
        np.testing.assert_allclose(u, pi_stop(x), atol=1e-12)
        np.testing.assert_allclose(u, [-A_MAX, A_MAX / 2], atol=1e-12)
        assert int(info.status) == Status.NONFINITE_NOMINAL


def test_command_always_in_box(mps):
    rng = np.random.default_rng(7)
    for x, u_nom in random_inputs(rng):
        u, _ = mps.step(x, snap(OBSTACLE, mps), u_nom)
        assert np.all(np.isfinite(u))
        assert np.all(u >= -A_MAX) and np.all(u <= A_MAX)


# ------------------------------------------------------------------------ 4. config errors
def test_mps_without_backup_policy_names_the_key():
    with pytest.raises(ConfigError, match=r"^backup_policy:"):
        load_filter(CONFIG, overrides={"method": "mps"})


def test_verify_step_with_mps_names_the_key():
    with pytest.raises(ConfigError, match=r"^verify_step:"):
        load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "verify_step": True})
    with pytest.raises(ConfigError, match=r"^tangent_layout:"):
        load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "tangent_layout": "rows"})


def test_pl_cbf_only_keys_at_their_defaults_are_accepted():
    """-p verify_step:=false is how a ROS command line switches a PL-CBF params file to a baseline."""
    f = load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "verify_step": False,
                                       "tangent_layout": "auto"})
    assert f.method == "mps" and not f.spec.verify_step


def test_gatekeeper_key_with_mps_names_the_key():
    """Another method's key is an error unless at its default (a node declares every key, so it passes
    them all: parameters.SCHEMA)."""
    with pytest.raises(ConfigError, match=r"^gatekeeper_switch_steps:"):
        load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "gatekeeper_switch_steps": 7})
    load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "stop", "gatekeeper_switch_steps": 5})


def test_unknown_method_names_the_key():
    with pytest.raises(ConfigError, match=r"^method:.*no_such_method"):
        load_filter(CONFIG, overrides={"method": "no_such_method", "backup_policy": "stop"})


def test_unknown_backup_policy_names_the_key():
    with pytest.raises(ConfigError, match=r"^backup_policy:.*'brake'"):
        load_filter(CONFIG, overrides={"method": "mps", "backup_policy": "brake"})
