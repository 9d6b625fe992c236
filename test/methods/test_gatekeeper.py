"""gatekeeper (methods/gatekeeper.py) on the double integrator, against a NumPy enumeration.

Reference (written from the definition, constants from the YAML files): a candidate with switching
step s holds the boxed u_nom over step 0, follows the nominal policy (here: the received command
held, no plan) over steps 1 .. s-1 and pi_stop after; its value is min h over samples 0 .. s + N.
The switching steps K D, ..., D are searched downward and the first positive one is committed
(remaining = s - 1); without one the previous commitment is continued (its stored inputs, here the
u_nom it was made with, while remaining > 0,
decremented), else the backup's own input pi_stop(x) is applied.
"""

import numpy as np
import pytest

from plcbf_ros.precision import enable_x64

enable_x64()

from plcbf_ros.config import ConfigError, load_filter  # noqa: E402
from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.core.status import Status  # noqa: E402
from plcbf_ros.methods.gatekeeper import GatekeeperState  # noqa: E402

from di_reference import A_MAX, CONFIG, DT, box, di_step, pi_stop, random_inputs, switched_value  # noqa: E402
D, K = 5, 4                         # gatekeeper_switch_steps, gatekeeper_candidates
SEARCH = [D * j for j in range(K, 0, -1)]     # 20, 15, 10, 5
FALLBACK = [-0.2, 0.125]


candidate_value = switched_value


def gatekeeper_reference(remaining, x, u_nom, obstacles):
    """(command, reported H, new remaining) from the definition."""
    for s in SEARCH:
        H = candidate_value(x, u_nom, s, obstacles)
        if H > 0:
            return box(u_nom), H, s - 1
    H_prev = candidate_value(x, u_nom, remaining, obstacles)
    if remaining > 0:
        return box(u_nom), H_prev, remaining - 1
    return box(pi_stop(x)), H_prev, 0


# ------------------------------------------------------------------------ fixtures / cases
@pytest.fixture(scope="module")
def gk():
    return load_filter(CONFIG, overrides={"method": "gatekeeper", "backup_policy": "stop", "nominal_policy": "nominal",
                                          "gatekeeper_switch_steps": D, "gatekeeper_candidates": K,
                                          "fallback_command": FALLBACK})


def snap(obstacles, filt):
    return make_snapshot(np.asarray(obstacles, float).reshape(-1, 7), 1.0, filt.spec.max_obstacles)


def st(r, u_nom=None):
    """A commitment with r steps left whose stored inputs are the boxed u_nom (the DI nominal policy holds
    the received command, so that is what a commitment made with this u_nom stores)."""
    u = COAST if u_nom is None else u_nom
    return GatekeeperState(np.int32(r), np.tile(box(u), (D * K, 1)))


OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
V0 = 1.0
COAST = np.array([0.0, 0.0])        # the nominal coasts at V0: each nominal step costs V0 dt of clearance


def _on_axis(px):
    return np.array([px, 0.0, V0, 0.0])


def _px_with_backup_value(H0):
    """px on the x axis where the backup from now (s = 0) has value H0 (the value is -px - const)."""
    return -10.0 + (candidate_value(_on_axis(-10.0), COAST, 0, OBSTACLE) - H0)


# ------------------------------------------------------------------------ 2. switching-time search
def test_reference_candidate_values_fall_by_v_dt_per_nominal_step():
    """Hand check of the reference: coasting s steps at V0 shortens the clearance by s V0 dt."""
    x = _on_axis(_px_with_backup_value(0.625))
    for s in [0] + SEARCH:
        assert candidate_value(x, COAST, s, OBSTACLE) == pytest.approx(0.625 - s * V0 * DT, abs=1e-6)


def test_commits_latest_safe_switch(gk):
    x = _on_axis(_px_with_backup_value(0.625))     # H(s) = 0.625 - 0.05 s: 20, 15 unsafe; 10 safe
    values = {s: candidate_value(x, COAST, s, OBSTACLE) for s in SEARCH}
    s_star = next(s for s in SEARCH if values[s] > 0)
    assert s_star == 10 and values[15] < -0.1 and values[10] > 0.1
    for remaining in (0, 3, 17):                   # the previous commitment does not matter when one is found
        u, info, new = gk.step_with_state(st(remaining), x, snap(OBSTACLE, gk), COAST)
        assert int(new.remaining) == s_star - 1
        np.testing.assert_array_equal(u, COAST)
        assert float(info.H[0]) == pytest.approx(values[s_star], abs=1e-8)
        assert int(info.status) == Status.OK


def test_largest_candidate_safe_commits_it(gk):
    x = _on_axis(-30.0)
    u_nom = np.array([0.3, -0.1])
    assert candidate_value(x, u_nom, SEARCH[0], OBSTACLE) > 1.0
    u, info, new = gk.step_with_state(st(0), x, snap(OBSTACLE, gk), u_nom)
    assert int(new.remaining) == SEARCH[0] - 1
    np.testing.assert_array_equal(u, u_nom)
    assert float(info.H[0]) == pytest.approx(candidate_value(x, u_nom, SEARCH[0], OBSTACLE), abs=1e-8)


def test_none_safe_keeps_previous_commitment(gk):
    x = _on_axis(_px_with_backup_value(0.2))       # H(5) = -0.05: no candidate; H(3) = 0.05
    assert all(candidate_value(x, COAST, s, OBSTACLE) < -0.04 for s in SEARCH)
    u, info, new = gk.step_with_state(st(3), x, snap(OBSTACLE, gk), COAST)
    np.testing.assert_array_equal(u, COAST)
    assert int(new.remaining) == 2
    assert float(info.H[0]) == pytest.approx(candidate_value(x, COAST, 3, OBSTACLE), abs=1e-8)
    assert float(info.H[0]) == pytest.approx(0.05, abs=1e-6)
    assert int(info.status) == Status.OK


def test_kept_commitment_replays_its_stored_inputs_not_the_live_nominal(gk):
    """The committed trajectory is applied as certified: its stored inputs, whatever the nominal says now,
    and its value is re-evaluated for those inputs (here braking along x for 3 steps, then pi_stop)."""
    x = _on_axis(_px_with_backup_value(0.2))
    stored = np.array([-0.3, 0.0])
    assert all(candidate_value(x, COAST, s, OBSTACLE) < -0.04 for s in SEARCH)
    u, info, new = gk.step_with_state(st(3, stored), x, snap(OBSTACLE, gk), COAST)
    np.testing.assert_array_equal(u, stored)
    assert int(new.remaining) == 2
    np.testing.assert_array_equal(new.inputs[0], stored)
    assert float(info.H[0]) == pytest.approx(candidate_value(x, stored, 3, OBSTACLE), abs=1e-8)
    assert candidate_value(x, stored, 3, OBSTACLE) > candidate_value(x, COAST, 3, OBSTACLE) + 1e-3


def test_none_safe_and_commitment_over_applies_backup(gk):
    x = _on_axis(_px_with_backup_value(0.2))
    u, info, new = gk.step_with_state(st(0), x, snap(OBSTACLE, gk), COAST)
    np.testing.assert_allclose(u, pi_stop(x), atol=1e-12)
    np.testing.assert_allclose(u, [-A_MAX, 0.0], atol=1e-12)
    assert int(new.remaining) == 0
    assert float(info.H[0]) == pytest.approx(candidate_value(x, COAST, 0, OBSTACLE), abs=1e-8)
    assert int(info.status) == Status.OK


def test_commitment_kept_even_when_it_is_no_longer_certified(gk):
    x = _on_axis(_px_with_backup_value(0.1))       # H(3) = -0.05 < 0: kept, reported as not safe
    u, info, new = gk.step_with_state(st(3), x, snap(OBSTACLE, gk), COAST)
    np.testing.assert_array_equal(u, COAST)
    assert int(new.remaining) == 2
    assert float(info.H[0]) == pytest.approx(-0.05, abs=1e-6)
    assert int(info.status) == Status.NO_SAFE_POLICY


def test_closed_loop_recommits_counts_down_then_brakes(gk):
    """step() in closed loop on the axis, coasting toward the obstacle from H(0) = 0.625. After t steps
    H_t(s) = 0.625 - 0.05 (t + s): s = 10 is certified for t <= 2, s = 5 for 3 <= t <= 7 (each step
    re-commits), then nothing is and the last commitment (4 left at t = 7) runs out; at t = 12 the
    backup takes over, still certified (H_12(0) = 0.025)."""
    gk.reset()
    x = _on_axis(_px_with_backup_value(0.625))
    obs = snap(OBSTACLE, gk)
    remaining, commands = [], []
    for _ in range(14):
        u_ref, H_ref, r_ref = gatekeeper_reference(int(gk.state.remaining), x, COAST, OBSTACLE)
        u, info = gk.step(x, obs, COAST)
        np.testing.assert_allclose(u, u_ref, atol=1e-12)
        assert float(info.H[0]) == pytest.approx(H_ref, abs=1e-8)
        assert int(gk.state.remaining) == r_ref
        remaining.append(r_ref)
        commands.append(u)
        x = di_step(x, u)
    assert remaining == [9, 9, 9, 4, 4, 4, 4, 4, 3, 2, 1, 0, 0, 0]
    np.testing.assert_array_equal(commands[:12], [COAST] * 12)
    np.testing.assert_allclose(commands[12], [-A_MAX, 0.0], atol=1e-12)
    gk.reset()
    assert int(gk.state.remaining) == 0


def _shift_onto(x, u_nom, obs, s_lo, s_hi):
    """x shifted along the x axis to where H(s_lo) and H(s_hi) straddle 0 symmetrically, or None."""
    def at(dx):
        return x + np.array([dx, 0.0, 0.0, 0.0])

    def mid(dx):
        return 0.5 * (candidate_value(at(dx), u_nom, s_lo, obs) + candidate_value(at(dx), u_nom, s_hi, obs))

    lo, hi = -5.0, 5.0
    if not (mid(lo) > 0 > mid(hi)):
        return None
    for _ in range(40):
        c = 0.5 * (lo + hi)
        lo, hi = (c, hi) if mid(c) > 0 else (lo, c)
    return at(lo)


def _cases():
    """2-D states, moving obstacles; most moved so that a chosen switching time is the latest safe one
    (or, with (0, 5), that none is)."""
    rng = np.random.default_rng(99)
    targets = [(15, 20), (10, 15), (5, 10), (0, 5), None]
    out = []
    for _ in range(60):
        if len(out) == 10:
            break
        i = len(out)
        x = np.array([rng.uniform(-7.0, -2.5), rng.uniform(-0.6, 0.6), rng.uniform(0.4, 1.4), rng.uniform(-0.3, 0.3)])
        obs = np.array([[0.0, rng.uniform(-0.5, 0.5), 0.0, rng.uniform(-0.3, 0.1), rng.uniform(-0.2, 0.2), 0.0, 0.8],
                        [rng.uniform(-1.0, 1.0), 2.5, 0.0, 0.0, -0.3, 0.0, 0.5]])
        u_nom = rng.uniform(-0.6, 0.6, size=2)
        remaining = int(rng.integers(1, D * K)) if i % 2 else 0
        target = targets[i % len(targets)]
        if target is not None:
            x = _shift_onto(x, u_nom, obs, *target)
            if x is None:
                continue
        out.append((remaining, x, u_nom, obs))
    return out


def test_matches_reference_on_2d_moving_obstacles(gk):
    outcomes = set()
    for remaining, x, u_nom, obs in _cases():
        values = [candidate_value(x, u_nom, s, obs) for s in SEARCH + [remaining]]
        if min(abs(v) for v in values) < 1e-6:
            continue                      # on a boundary: either answer is right
        u_ref, H_ref, r_ref = gatekeeper_reference(remaining, x, u_nom, obs)
        u, info, new = gk.step_with_state(st(remaining, u_nom), x, snap(obs, gk), u_nom)
        committed = next((s for s in SEARCH if values[SEARCH.index(s)] > 0), None)
        outcomes.add(committed if committed is not None else ("kept" if remaining > 0 else "backup"))
        np.testing.assert_allclose(u, u_ref, atol=1e-10)
        assert int(new.remaining) == r_ref
        assert float(info.H[0]) == pytest.approx(H_ref, abs=1e-8)
    assert {15, 10, 5} <= outcomes and outcomes & {"kept", "backup"}, outcomes


# ------------------------------------------------------------------------ determinism
def test_same_inputs_same_outputs(gk):
    x = np.array([-4.0, 0.3, 0.9, -0.1])
    obs = np.array([[0.0, 0.0, 0.0, -0.1, 0.05, 0.0, 1.0]])
    u_nom = np.array([0.2, 0.05])
    a = gk.step_with_state(st(4, u_nom), x, snap(obs, gk), u_nom)
    b = gk.step_with_state(st(4, u_nom), x, snap(obs, gk), u_nom)
    np.testing.assert_array_equal(a[0], b[0])
    for la, lb in zip(a[1], b[1]):
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    assert int(a[2].remaining) == int(b[2].remaining)


def test_step_equals_step_with_held_state(gk):
    x = _on_axis(_px_with_backup_value(0.2))
    obs = snap(OBSTACLE, gk)
    gk.state = st(3)
    u1, info1, new1 = gk.step_with_state(gk.state, x, obs, COAST)
    assert int(gk.state.remaining) == 3              # the pure step leaves the held state alone
    u2, info2 = gk.step(x, obs, COAST)
    np.testing.assert_array_equal(u1, u2)
    for la, lb in zip(info1, info2):
        np.testing.assert_array_equal(np.asarray(la), np.asarray(lb))
    assert int(gk.state.remaining) == int(new1.remaining) == 2
    gk.reset()


# ------------------------------------------------------------------------ 3. faults
def test_nonfinite_state_gives_fallback_and_drops_commitment(gk):
    assert np.asarray(gk.params.fallback_u).tolist() == FALLBACK
    x = np.array([np.nan, 0.0, 1.0, 0.0])
    u, info, new = gk.step_with_state(st(7), x, snap(OBSTACLE, gk), COAST)
    np.testing.assert_array_equal(u, FALLBACK)
    assert int(info.status) == Status.NONFINITE_STATE
    assert int(new.remaining) == 0


def test_nonfinite_snapshot_gives_fallback_and_drops_commitment(gk):
    obs = OBSTACLE.copy()
    obs[0, 0] = np.inf
    u, info, new = gk.step_with_state(st(7), _on_axis(-30.0), snap(obs, gk), COAST)
    np.testing.assert_array_equal(u, FALLBACK)
    assert int(info.status) == Status.NONFINITE_SNAPSHOT
    assert int(new.remaining) == 0


def test_nonfinite_nominal_uses_backup_and_drops_commitment(gk):
    x = np.array([-30.0, 0.5, 1.0, 0.05])          # far away: a finite nominal would be committed
    for u_nom in ([np.nan, 0.0], [0.0, -np.inf]):
        u, info, new = gk.step_with_state(st(7), x, snap(OBSTACLE, gk), np.array(u_nom))
        assert np.all(np.isfinite(u))
        np.testing.assert_allclose(u, pi_stop(x), atol=1e-12)
        np.testing.assert_allclose(u, [-A_MAX, -A_MAX / 2], atol=1e-12)
        assert int(info.status) == Status.NONFINITE_NOMINAL
        assert int(new.remaining) == 0


def test_command_always_in_box(gk):
    rng = np.random.default_rng(3)
    for x, u_nom in random_inputs(rng):
        u, _, _ = gk.step_with_state(st(int(rng.integers(0, 30))), x, snap(OBSTACLE, gk), u_nom)
        assert np.all(np.isfinite(u))
        assert np.all(u >= -A_MAX) and np.all(u <= A_MAX)


# ------------------------------------------------------------------------ 4. config errors
BASE = {"method": "gatekeeper", "backup_policy": "stop", "nominal_policy": "nominal"}


def test_zero_candidates_names_the_key():
    with pytest.raises(ConfigError, match=r"^gatekeeper_candidates:"):
        load_filter(CONFIG, overrides={**BASE, "gatekeeper_candidates": 0})


def test_zero_switch_steps_names_the_key():
    with pytest.raises(ConfigError, match=r"^gatekeeper_switch_steps:"):
        load_filter(CONFIG, overrides={**BASE, "gatekeeper_switch_steps": 0})


def test_without_backup_policy_names_the_key():
    with pytest.raises(ConfigError, match=r"^backup_policy:"):
        load_filter(CONFIG, overrides={"method": "gatekeeper", "nominal_policy": "nominal"})


def test_nominal_equal_to_backup_names_the_key():
    with pytest.raises(ConfigError, match=r"^nominal_policy:"):
        load_filter(CONFIG, overrides={**BASE, "nominal_policy": "stop"})


def test_verify_step_with_gatekeeper_names_the_key():
    with pytest.raises(ConfigError, match=r"^verify_step:"):
        load_filter(CONFIG, overrides={**BASE, "verify_step": True})
