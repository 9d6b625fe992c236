"""FilterRuntime (plcbf_ros/runtime.py): input supervision, faults and fallback, without ROS.

All times are explicit (seconds), so nothing here depends on a clock.
"""
import math
import time

import numpy as np
import pytest

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import LEVEL_ERROR, LEVEL_OK, LEVEL_WARN, FilterRuntime, decision_values, level_of

OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
# Heading at the obstacle: the filter intervenes (status OK, 'stop' has the largest H_T).
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
U_NOM = np.array([0.5, 0.0])
TIMEOUTS = {"state": 0.5, "obstacles": 0.0, "friction": 0.0, "nominal": 0.5}


@pytest.fixture
def filt(di_shipped):
    return di_shipped


def _runtime(filt, **kw):
    kw.setdefault("timeouts", dict(TIMEOUTS))
    return FilterRuntime(filt, **kw)


def _ref(filt, x, u_nom, obstacles=OBSTACLE, friction=1.0):
    return filt.step(x, make_snapshot(obstacles, friction, filt.spec.max_obstacles), u_nom)


def _safest(filt, x, obstacles=OBSTACLE, u_nom=None):
    """info.u_policy[argmax H] at x, the nominal slot filled with the fallback command (zeros)."""
    _, info = _ref(filt, x, np.zeros(filt.m) if u_nom is None else u_nom, obstacles)
    return np.asarray(info.u_policy)[int(np.argmax(info.H))]


def _fed(filt, t=10.0, **kw):
    rt = _runtime(filt, **kw)
    rt.on_state(X_NEAR, t)
    rt.on_obstacles(OBSTACLE, t)
    return rt


def test_ok_path_equals_filter_step(filt, monkeypatch):
    rt = _fed(filt)
    step, step_ms = filt.step, []

    def timed_step(*args, **kwargs):              # the filter step as the runtime calls it, timed from inside
        t = time.perf_counter()
        out = step(*args, **kwargs)
        step_ms.append((time.perf_counter() - t) * 1e3)
        return out

    monkeypatch.setattr(filt, "step", timed_step)
    t0 = time.perf_counter()
    d = rt.on_nominal(U_NOM, 10.01)
    call_ms = (time.perf_counter() - t0) * 1e3
    monkeypatch.undo()
    u_ref, info_ref = _ref(filt, X_NEAR, U_NOM)
    assert d.status == Status.OK and d.level == LEVEL_OK
    assert np.array_equal(d.u, u_ref)
    assert np.linalg.norm(d.u - U_NOM) > 0.1          # the filter did intervene
    assert np.array_equal(d.info.H, info_ref.H)
    assert int(d.info.selected) == int(info_ref.selected)
    assert filt.policy_names[int(info_ref.selected)] in d.detail
    assert np.array_equal(d.u_nom, U_NOM)
    # solve_ms: milliseconds around the filter step (snapshot and step), inside the call
    assert len(step_ms) == 1 and step_ms[0] <= d.solve_ms <= call_ms, (step_ms, d.solve_ms, call_ms)
    assert rt.last_decision is d


def test_no_state_before_any_state(filt):
    rt = _runtime(filt, fallback_command=[0.1, -0.2])
    rt.on_obstacles(OBSTACLE, 1.0)
    d = rt.on_nominal(U_NOM, 1.0)
    assert d.status == Status.NO_STATE and d.level == LEVEL_ERROR
    assert d.info is None                                # no state: nothing to evaluate
    assert np.array_equal(d.u, [0.1, -0.2])
    assert rt.periodic(1.0)[1] == Status.NO_STATE


def test_stale_state_uses_safest_policy_at_last_good_state(filt):
    rt = _fed(filt, t=10.0)
    d = rt.on_nominal(U_NOM, 10.6)                        # 0.6 s > state_timeout 0.5 s
    assert d.status == Status.STALE_STATE and d.level == LEVEL_ERROR
    assert "0.600 s old" in d.detail and "state_timeout" in d.detail
    expected = _safest(filt, X_NEAR)
    assert np.array_equal(d.u, expected)
    assert np.allclose(expected, [-0.5, 0.0])             # 'stop' is the safest policy there
    # exactly at the timeout it is still fresh
    rt2 = _fed(filt, t=10.0)
    assert rt2.on_nominal(U_NOM, 10.5).status == Status.OK


def test_stale_state_with_fallback_mode_command(filt):
    rt = _fed(filt, t=10.0, fallback_mode="command", fallback_command=[0.2, -0.3])
    d = rt.on_nominal(U_NOM, 11.0)
    assert d.status == Status.STALE_STATE
    assert np.array_equal(d.u, [0.2, -0.3])
    assert d.info is None


def test_fallback_command_is_clipped_to_input_box(filt):
    rt = _fed(filt, t=10.0, fallback_mode="command", fallback_command=[3.0, -3.0])
    assert np.array_equal(rt.on_nominal(U_NOM, 11.0).u, [0.5, -0.5])


def test_recovery_to_ok_when_fresh_state_returns(filt):
    rt = _fed(filt, t=10.0)
    assert rt.on_nominal(U_NOM, 11.0).status == Status.STALE_STATE
    rt.on_state(X_NEAR, 11.0)
    d = rt.on_nominal(U_NOM, 11.05)
    assert d.status == Status.OK
    assert np.array_equal(d.u, _ref(filt, X_NEAR, U_NOM)[0])


def test_stale_obstacles_when_required_and_never_received(filt):
    rt = _runtime(filt, timeouts={**TIMEOUTS, "obstacles": 0.3})
    rt.on_state(X_NEAR, 5.0)
    d = rt.on_nominal(U_NOM, 5.0)
    assert d.status == Status.STALE_OBSTACLES
    assert "never received" in d.detail and "obstacles_timeout" in d.detail
    assert np.all(np.isfinite(d.u))
    rt.on_obstacles(OBSTACLE, 5.1)
    assert rt.on_nominal(U_NOM, 5.2).status == Status.OK
    d = rt.on_nominal(U_NOM, 5.5)                         # 0.4 s > 0.3 s
    assert d.status == Status.STALE_OBSTACLES and "0.400 s old" in d.detail


def test_obstacles_timeout_zero_means_no_obstacles_needed(filt):
    rt = _runtime(filt)
    rt.on_state(X_NEAR, 5.0)
    d = rt.on_nominal(U_NOM, 5.0)
    assert d.status == Status.OK
    assert np.array_equal(d.u, _ref(filt, X_NEAR, U_NOM, obstacles=None)[0])


def test_input_error_reported_and_cleared_by_good_state(filt):
    rt = _fed(filt, t=10.0)
    detail = "JointState names: missing ['px']; unknown ['x']"
    rt.on_input_error("state", Status.BAD_NAMES, detail)
    d = rt.on_nominal(U_NOM, 10.01)
    assert d.status == Status.BAD_NAMES and d.level == LEVEL_ERROR
    assert detail in d.detail and d.detail.startswith("state:")
    assert np.array_equal(d.u, _safest(filt, X_NEAR))   # last good state still used for the fallback
    assert rt.periodic(10.02)[1] == Status.BAD_NAMES
    rt.on_state(X_NEAR, 10.03)
    assert rt.on_nominal(U_NOM, 10.04).status == Status.OK


@pytest.mark.parametrize("mu", [0.0, -0.5, math.nan, math.inf])
def test_bad_friction_is_nonfinite_snapshot(filt, mu):
    rt = _fed(filt, t=10.0)
    rt.on_friction(mu, 10.0)
    d = rt.on_nominal(U_NOM, 10.01)
    assert d.status == Status.NONFINITE_SNAPSHOT
    assert "friction" in d.detail
    assert np.all(np.isfinite(d.u))
    rt.on_friction(0.8, 10.02)
    d = rt.on_nominal(U_NOM, 10.03)
    assert d.status == Status.OK
    assert np.array_equal(d.u, _ref(filt, X_NEAR, U_NOM, friction=0.8)[0])


def test_unusable_nominal_gives_finite_command(filt):
    rt = _fed(filt, t=10.0)
    d = rt.on_nominal(None, 10.01)
    assert d.status == Status.NONFINITE_NOMINAL and d.level == LEVEL_ERROR
    assert np.all(np.isfinite(d.u)) and d.u.shape == (2,)
    assert d.u_nom is None
    assert "nominal" in d.detail
    u_ref, _ = _ref(filt, X_NEAR, np.full(2, np.nan))
    assert np.array_equal(d.u, u_ref)


def test_exception_in_filter_step_is_internal_error(filt, monkeypatch):
    rt = _fed(filt, t=10.0, fallback_command=[0.1, 0.1])

    def boom(*a, **k):
        raise RuntimeError("boom")

    monkeypatch.setattr(filt, "step", boom)
    monkeypatch.setattr(filt, "step_with_state", boom)    # the fallback's evaluation (no commitment) too
    d = rt.on_nominal(U_NOM, 10.01)                       # must not raise
    assert d.status == Status.INTERNAL_ERROR
    assert "boom" in d.detail
    assert np.array_equal(d.u, [0.1, 0.1])               # safest-policy evaluation failed too
    assert "fixed command" in d.detail
    # stale-state fallback whose evaluation raises: fixed command, never a raise
    d = rt.on_nominal(U_NOM, 10.6)
    assert d.status == Status.STALE_STATE and np.array_equal(d.u, [0.1, 0.1])


def test_periodic_stale_nominal(filt):
    rt = _fed(filt, t=10.0, stale_state_rule="last_state")
    decision, status, detail = rt.periodic(10.0)
    # idle, not a fault: WARN (a normal start-up, or a planner on another topic), nothing published
    assert decision is None and status == Status.WAITING_FOR_NOMINAL and level_of(status) == LEVEL_WARN
    assert detail == "waiting for the first nominal command"          # the inputs are good: nothing else to say
    rt.on_nominal(U_NOM, 10.1)
    decision, status, _ = rt.periodic(10.3)               # 0.2 s: fresh
    assert decision is None and status == Status.OK
    rt.on_state(X_NEAR, 10.6)                             # keep the state fresh
    decision, status, detail = rt.periodic(10.7)          # 0.6 s > nominal_timeout 0.5 s
    assert status == Status.STALE_NOMINAL and decision is not None
    assert decision.status == Status.STALE_NOMINAL and "nominal_timeout" in detail
    assert np.array_equal(decision.u, _safest(filt, X_NEAR))


def test_waiting_for_the_first_nominal_names_the_missing_inputs_but_stays_a_warning(filt):
    rt = _runtime(filt)
    decision, status, detail = rt.periodic(10.0)
    assert decision is None and status == Status.WAITING_FOR_NOMINAL and level_of(status) == LEVEL_WARN
    assert detail == "waiting for the first nominal command (meanwhile: no state received yet)"
    rt.on_state(X_NEAR, 10.0)
    rt.on_obstacles(OBSTACLE, 10.0)
    assert rt.periodic(10.1) == (None, Status.WAITING_FOR_NOMINAL, "waiting for the first nominal command")


def test_periodic_disabled_nominal_timeout_reports_input_problems(filt):
    rt = _fed(filt, t=10.0, timeouts={**TIMEOUTS, "nominal": 0.0})
    assert rt.periodic(10.1) == (None, Status.OK, "ready")
    decision, status, _ = rt.periodic(11.0)
    assert decision is None and status == Status.STALE_STATE


@pytest.mark.parametrize("timeouts, key", [
    ({"state": -1.0}, "state_timeout"),
    ({"nominal": math.nan}, "nominal_timeout"),
    ({"obstacles": -0.1}, "obstacles_timeout"),
    ({"friction": -2}, "friction_timeout"),
    ({"speed": 1.0}, "speed_timeout"),
])
def test_invalid_timeouts_raise_naming_the_key(filt, timeouts, key):
    with pytest.raises(ValueError, match=key):
        FilterRuntime(filt, timeouts)


def test_invalid_fallback_mode_and_command_raise(filt):
    with pytest.raises(ValueError, match="fallback_mode"):
        FilterRuntime(filt, {}, fallback_mode="bogus")
    with pytest.raises(ValueError, match="fallback_command"):
        FilterRuntime(filt, {}, fallback_command=[0.0])
    with pytest.raises(ValueError, match="fallback_command"):
        FilterRuntime(filt, {}, fallback_command=[0.0, math.nan])


def test_status_log_states_transitions_once():
    """A stale nominal lasting minutes is logged once, and its recovery once (issue: 58 identical lines)."""
    from plcbf_ros.runtime import StatusLog

    log = StatusLog()
    seq = [Status.OK, Status.STALE_NOMINAL, Status.STALE_NOMINAL, Status.STALE_NOMINAL, Status.OK, Status.OK,
           Status.NO_SAFE_POLICY, Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE, Status.STALE_STATE, Status.OK]
    assert [log.update(s) for s in seq] == [None, "error", None, None, "recovered", None, "warn", None, "warn",
                                            "error", "recovered"]


# ------------------------------------------ what /diagnostics says about the published command

def test_diagnostics_of_a_fallback_describe_the_fallback_not_the_last_qp(filt):
    rt = _fed(filt, t=10.0, stale_state_rule="last_state")
    ok = rt.on_nominal(U_NOM, 10.01)                      # a QP step first: 'last QP' values exist
    d = rt.on_nominal(U_NOM, 10.6)                        # stale state: the safest policy's control
    v = decision_values(d, d.u, filt.policy_names)
    _, info = _ref(filt, X_NEAR, np.zeros(2))             # independent: argmax H_T at the last good state
    safest = filt.policy_names[int(np.argmax(info.H))]
    assert safest == "stop" and np.allclose(d.u, [-0.5, 0.0])
    assert d.fallback and v["fallback"] is True
    assert v["selected_policy"] == "stop"
    assert v["qp_feasible"] == "n/a" and v["verify_scale"] == "n/a"
    assert v["intervention_norm"] == pytest.approx(float(np.linalg.norm(np.array([-0.5, 0.0]) - U_NOM)))
    assert v["intervening"] is True
    assert decision_values(ok, ok.u, filt.policy_names)["qp_feasible"] is True


def test_diagnostics_of_a_fixed_fallback_command(filt):
    rt = _fed(filt, t=10.0, fallback_mode="command", fallback_command=[0.5, 0.0])
    d = rt.on_nominal(U_NOM, 10.6)
    v = decision_values(d, d.u, filt.policy_names)
    assert v["selected_policy"] == "fallback_command"
    assert v["intervening"] is False and v["intervention_norm"] == 0.0   # the fixed command equals this nominal


def test_intervening_is_whether_the_command_differs_from_the_nominal(filt):
    rt = _fed(filt, t=10.0)
    near = rt.on_nominal(U_NOM, 10.01)                    # heading at the obstacle: changed
    v = decision_values(near, near.u, filt.policy_names)
    assert np.linalg.norm(near.u - U_NOM) > 0.1 and v["intervening"] is True and v["fallback"] is False
    assert v["selected_policy"] == filt.policy_names[int(near.info.selected)]
    rt.on_state(np.array([-5.0, 4.0, 0.0, 0.0]), 10.02)   # far off the obstacle's line, at rest
    far = rt.on_nominal(np.array([0.1, 0.0]), 10.03)
    v = decision_values(far, far.u, filt.policy_names)
    assert far.status == Status.OK and np.array_equal(far.u, [0.1, 0.0])
    assert v["intervening"] is False and v["intervention_norm"] == 0.0


def test_stale_nominal_fallback_has_no_nominal_and_intervenes(filt):
    rt = _fed(filt, t=10.0)
    rt.on_nominal(U_NOM, 10.0)
    rt.on_state(X_NEAR, 10.55)
    d, status, _ = rt.periodic(10.6)
    v = decision_values(d, d.u, filt.policy_names)
    assert status == Status.STALE_NOMINAL and d.u_nom is None
    assert v["intervening"] is True and v["intervention_norm"] == "n/a" and v["selected_policy"] == "stop"


def test_every_key_a_message_can_carry_is_in_the_fixed_key_set(filt):
    """What decision_values and DeadlineMonitor report, for a step, a fallback, shadow mode and a stall, lies inside DIAGNOSTIC_KEYS (a new key left out of it would flicker in a monitor's rows);
    every_key puts any such set in one order, 'n/a' where it has no value."""
    from plcbf_ros.runtime import DIAGNOSTIC_KEYS, DeadlineMonitor, diagnostic_keys, every_key, given

    rt = _fed(filt, t=10.0)
    step = rt.on_nominal(U_NOM, 10.01)
    fallback = rt.on_nominal(U_NOM, 10.6)                 # stale state
    rt.on_state(X_NEAR, 10.6)
    rt.mode = "shadow"
    shadow = rt.on_nominal(U_NOM, 10.61)
    assert step.status == Status.OK and fallback.fallback and shadow.shadow_u is not None
    seen = set()
    for d in (step, fallback, shadow):
        seen |= set(decision_values(d, d.u, filt.policy_names))
    mon = DeadlineMonitor(0.05, 2.0)
    seen |= set(mon.on_command(1.0, 0.99))
    seen |= set(mon.on_command(2.0, None))                # the status timer's command after a stall
    seen |= set(mon.totals())
    missing = seen - set(DIAGNOSTIC_KEYS)
    assert not missing, missing
    keys = diagnostic_keys(filt.policy_names)
    assert len(set(keys)) == len(keys) == len(DIAGNOSTIC_KEYS) + 2 * len(filt.policy_names)
    a = every_key(decision_values(step, step.u, filt.policy_names), keys)
    b = every_key({"status_code": 13}, keys)
    assert list(a) == list(b) == list(keys)
    assert b["cmd"] == "n/a" and given(b) == {"status_code": 13}
