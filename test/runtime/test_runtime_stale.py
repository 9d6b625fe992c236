"""The stale-state rule and the deadline monitor (plcbf_ros/runtime.py, core/predict.py), without ROS.

A stale state is answered by a policy run closed loop on the state predicted through the commands already
sent (stale_state_rule 'predict'), then by the model's safe action once the prediction spans more than the
certificate's horizon; never by one command held open loop. References are NumPy from the equations: the
double integrator's exact piecewise-constant-input solution p += v h + a h^2 / 2, v += a h.
"""
import numpy as np
import pytest

from plcbf_ros.core.predict import make_predictor, predict_through, safe_action
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import DeadlineMonitor, FilterRuntime, decision_values

OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])          # heading at the obstacle at 1.5 m/s
TIMEOUTS = {"state": 0.5, "obstacles": 0.0, "friction": 0.0, "nominal": 0.0}


def _di_exact(x, t_state, commands, t):
    """Double integrator under the piecewise-constant commands [(t_k, u_k)] from t_state to t (exact)."""
    x = np.array(x, float)
    times = [c[0] for c in commands] + [np.inf]
    s = t_state
    for k, (tk, u) in enumerate(commands):
        lo, hi = max(s, tk if k else -np.inf), min(t, times[k + 1])
        if hi <= lo:
            continue
        h, a = hi - lo, np.asarray(u, float)
        x[0:2] += x[2:4] * h + 0.5 * a * h * h
        x[2:4] += a * h
        s = hi
    return x


@pytest.fixture
def filt(di_shipped):
    return di_shipped


def _runtime(filt, t=10.0, **kw):
    rt = FilterRuntime(filt, dict(TIMEOUTS), **kw)
    rt.on_state(X_NEAR, t)
    rt.on_obstacles(OBSTACLE, t)
    return rt


def test_predict_through_matches_the_exact_piecewise_solution(filt):
    pred = make_predictor(filt.spec.model)
    cmds = [(9.9, [0.5, 0.0]), (10.2, [-0.5, 0.3]), (10.25, [0.1, -0.5]), (11.0, [0.0, 0.0])]
    for t in (10.0, 10.1, 10.22, 10.8, 12.5):
        got = predict_through(pred, X_NEAR, 10.0, cmds, t, 1.0, 0.05)
        assert np.allclose(got, _di_exact(X_NEAR, 10.0, cmds, t), atol=1e-9), t
    assert np.array_equal(predict_through(pred, X_NEAR, 10.0, [], 11.0, 1.0, 0.05), X_NEAR)
    # a command published before the state is the one in force at the state
    assert np.allclose(predict_through(pred, X_NEAR, 10.0, cmds[:1], 10.5, 1.0, 0.05),
                       _di_exact(X_NEAR, 10.0, [(10.0, [0.5, 0.0])], 10.5), atol=1e-9)


def test_stale_state_is_filtered_at_the_predicted_state(filt, monkeypatch):
    rt = _runtime(filt)
    sent = [(10.05, rt.on_nominal(np.array([0.5, 0.0]), 10.05).u), (10.3, rt.on_nominal(np.array([0.2, 0.1]), 10.3).u)]
    seen = []
    step = filt.step

    def spy(x, *a, **k):
        seen.append(np.array(x, float))
        return step(x, *a, **k)

    step_with_state = filt.step_with_state

    def spy_with_state(state, x, *a, **k):     # the fallback's evaluation, without committing state
        seen.append(np.array(x, float))
        return step_with_state(state, x, *a, **k)

    monkeypatch.setattr(filt, "step", spy)
    monkeypatch.setattr(filt, "step_with_state", spy_with_state)
    d = rt.on_nominal(np.array([0.5, 0.0]), 10.7)              # 0.7 s > state_timeout: stale
    assert d.status == Status.STALE_STATE and d.fallback and d.fallback_rule == "policy_predicted"
    x_ref = _di_exact(X_NEAR, 10.0, sent, 10.7)
    assert np.allclose(seen[-1], x_ref, atol=1e-9)
    _, info = step(x_ref, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles), np.zeros(2))
    assert np.allclose(d.u, np.asarray(info.u_policy)[int(np.argmax(info.H))], atol=1e-9)
    assert decision_values(d, d.u, filt.policy_names)["fallback_rule"] == "policy_predicted"


def _stale_closed_loop(filt, rule, seconds=4.0, period=0.05):
    """The true double integrator driven for ``seconds`` by the runtime while its state stays stale (the
    last state received at 10.0 s): its final velocity."""
    rt = _runtime(filt, stale_state_rule=rule)
    x, t = X_NEAR.copy(), 10.0
    for _ in range(int(round(seconds / period))):
        u = rt.on_nominal(np.array([0.5, 0.0]), t).u
        x = _di_exact(x, 0.0, [(0.0, u)], period)
        t += period
    return x


def test_predict_through_models_the_robots_command_timeout(filt):
    """hold_limit 0.2 s with the double integrator's brake law: the command [0.5, 0] published at 10.0 is
    held to 10.2, then the robot brakes, a = -a_max sign(v) while |v| > 0.1 (saturated here: v stays above
    0.3 m/s), exact under held inputs: x(t) from the piecewise solution with -a_max from 10.2 on."""
    pred = make_predictor(filt.spec.model)
    a_max = float(filt.spec.model.u_max[0])
    x0 = np.array([-5.0, 0.2, 1.5, 0.4])
    cmds = [(10.0, [0.5, 0.0])]
    brake = [(10.2, [-a_max * np.sign(1.6), -a_max * np.sign(0.4)])]
    for t in (10.1, 10.2, 10.5, 10.6):
        got = predict_through(pred, x0, 10.0, cmds, t, 1.0, 0.05, hold_limit=0.2,
                              safe=lambda x: safe_action(filt.spec.model, x))
        ref = _di_exact(x0, 10.0, cmds + brake, t)
        assert abs(ref[3]) > 0.1 and np.allclose(got, ref, atol=1e-9), (t, got, ref)
    # without the limit the command is held throughout (the robot without a timeout)
    held = predict_through(pred, x0, 10.0, cmds, 10.6, 1.0, 0.05)
    assert np.allclose(held, _di_exact(x0, 10.0, cmds, 10.6), atol=1e-9)


def test_the_stale_state_fallback_predicts_with_the_robots_timeout(filt):
    """The runtime hands robot_cmd_timeout to the prediction: 0.6 s after the state, with one command sent at
    10.02 and a robot timeout of 0.2 s, the predicted state is the one braked from 10.22 on."""
    a_max = float(filt.spec.model.u_max[0])
    rt = _runtime(filt, robot_cmd_timeout=0.2)
    u0 = rt.on_nominal(np.array([0.5, 0.0]), 10.02).u
    xp, rule = rt._fallback_state(10.6)
    v1 = X_NEAR[2:4] + np.asarray(u0) * 0.2
    assert abs(v1[0]) > 0.3 and rule == "policy_predicted"
    brake = [(10.22, [-a_max * np.sign(v1[0]), -a_max * np.clip(v1[1] / 0.1, -1, 1)])]
    if abs(v1[1]) < 0.1:         # the lateral axis is in the brake law's linear band: not a held input
        xp, ref = xp[[0, 2]], _di_exact(X_NEAR, 10.0, [(10.02, u0)] + brake, 10.6)[[0, 2]]
    else:
        ref = _di_exact(X_NEAR, 10.0, [(10.02, u0)] + brake, 10.6)
    assert np.allclose(xp, ref, atol=1e-9), (xp, ref)
    with pytest.raises(ValueError, match="robot_cmd_timeout"):
        FilterRuntime(filt, dict(TIMEOUTS), robot_cmd_timeout=-1.0)


def test_stale_state_policy_runs_closed_loop_not_held_open_loop(filt):
    """With 'predict' the stop policy takes the robot off its 1.5 m/s towards the obstacle without reversing
    it (the policies, evaluated on the predicted state, end near rest); with 'last_state' the stop policy's
    first control (-0.5, 0) is held open loop once the state is stale (after 0.5 s) and the robot is driven
    backwards (about 1.5 - 0.5 x 3.5 s)."""
    v_pred = _stale_closed_loop(filt, "predict")[2:4]
    v_held = _stale_closed_loop(filt, "last_state")[2:4]
    assert v_pred[0] > -0.05 and np.linalg.norm(v_pred) < 0.3, v_pred
    assert v_held[0] < -0.2, v_held


def test_past_the_horizon_the_models_safe_action(filt):
    rt = _runtime(filt)
    horizon = filt.spec.horizon_steps * filt.spec.dt
    u0 = rt.on_nominal(np.array([0.5, 0.0]), 10.02).u
    d = rt.on_nominal(np.array([0.5, 0.0]), 10.0 + horizon + 0.1)
    assert d.fallback and d.fallback_rule == "safe_action" and "horizon" in d.detail
    x_ref = _di_exact(X_NEAR, 10.0, [(10.02, u0)], 10.0 + horizon + 0.1)
    a_max = float(filt.spec.model.u_max[0])
    assert np.allclose(d.u, -a_max * np.clip(x_ref[2:4] / 0.1, -1, 1), atol=1e-9)
    assert decision_values(d, d.u, filt.policy_names)["selected_policy"] == "fallback_command"


def test_safe_action_per_model():
    from plcbf_ros.models import make_model

    quad = make_model("quadrotor")
    assert np.array_equal(safe_action(quad, np.ones(12)), np.zeros(4))          # hover: zero deviation
    di = make_model("double_integrator")
    assert np.allclose(safe_action(di, [0, 0, 0.05, -3.0]), [-0.5 * 0.5, 0.5])  # brake, clipped law
    veh = make_model("vehicle")
    x = np.zeros(8)
    x[6], x[7] = 0.01, 500.0
    lo, hi = np.asarray(veh.u_min), np.asarray(veh.u_max)
    assert np.allclose(safe_action(veh, x), np.clip([-0.08, 20.0 * (-4000.0 - 500.0)], lo, hi))
    uni = make_model("unicycle")
    assert np.allclose(safe_action(uni, np.zeros(3)), np.clip([0.0, 0.0], uni.u_min, uni.u_max))
    assert np.all(np.isfinite(safe_action(di, [0, 0, np.nan, 1.0])))


def test_unknown_stale_state_rule_is_refused(filt):
    with pytest.raises(ValueError, match="stale_state_rule"):
        FilterRuntime(filt, dict(TIMEOUTS), stale_state_rule="hold")


# ------------------------------------------------------------------------------- deadlines
def test_deadline_misses_gaps_and_stalls():
    m = DeadlineMonitor(0.05, stall_periods=5)
    v = m.on_command(1.00, sent=0.99)
    assert v["deadline_met"] is True and "cmd_gap_ms" not in v and v["deadline_misses"] == 0
    v = m.on_command(1.05, sent=0.98)                     # answered 70 ms after its nominal was sent
    assert v["deadline_met"] is False and v["deadline_misses"] == 1
    assert v["cmd_gap_ms"] == pytest.approx(50.0) and v["answer_age_ms"] == pytest.approx(70.0)
    v = m.on_command(1.29, sent=1.27)                     # a 0.24 s gap: late, but not a stall (<= 0.25 s)
    assert v["stalls"] == 0 and "stall_s" not in v
    # a 1.5 s freeze: 29 nominals skipped unanswered (all older than a period), the newest answered in time
    skipped = [1.30 + 0.05 * k for k in range(29)]
    v = m.on_command(2.79, sent=2.78, skipped_sent=skipped)
    assert v["stall_s"] == pytest.approx(1.5) and v["stall_start_s"] == pytest.approx(1.29)
    assert v["stalls"] == 1 and v["longest_cmd_gap_ms"] == pytest.approx(1500.0)
    assert v["periods_without_cmd"] == 4 + 29            # the 0.24 s gap (round(4.8) - 1) and the freeze
    assert v["deadline_misses"] == 1 + sum(2.79 - s > 0.05 for s in skipped) == 30
    assert "1.500 s" in v["last_stall"]
    v = m.on_command(2.80)                                # a status-timer command: a gap, no deadline
    assert "deadline_met" not in v and v["deadline_misses"] == 30
    v = m.on_command(2.0, sent=2.0)                       # the clock went back: no gap, no stall
    assert "cmd_gap_ms" not in v and v["stalls"] == 1


def test_a_silent_planner_is_not_a_stalled_filter():
    """The status timer repeats the fallback every keepalive s while the nominal is stale: those gaps, and the
    one to the first answer after it, are not stalls; a timer command 1.5 s late (a frozen process) is. The
    periods without a command count every gap alike (what the robot saw)."""
    m = DeadlineMonitor(0.05, stall_periods=5, keepalive=0.5)
    m.on_command(1.0, sent=1.0)
    for t in (1.3, 1.8, 2.3):                             # nominal stale after 0.3 s: timer commands
        v = m.on_command(t)
    v = m.on_command(2.75, sent=2.74)                     # the planner is back
    assert v["stalls"] == 0
    assert v["periods_without_cmd"] == 5 + 9 + 9 + 8      # round(gap / 0.05) - 1 for 0.3, 0.5, 0.5, 0.45 s
    assert v["longest_cmd_gap_ms"] == pytest.approx(500.0)
    v = m.on_command(4.75)                                # the next timer command, 1.5 s after the last tick
    assert v["stalls"] == 1 and v["stall_s"] == pytest.approx(2.0)
    assert v["periods_without_cmd"] == 31 + round(2.0 / 0.05) - 1


def test_a_freeze_ended_by_a_timer_command_counts_all_its_periods():
    """A filter frozen 1.5 s after an answer; on resuming its overdue status timer fires before the queued
    nominals are read: the gap ends at a timer command, and all its periods are still counted."""
    m = DeadlineMonitor(0.05, stall_periods=5, keepalive=0.4)
    m.on_command(2.0, sent=2.0)
    v = m.on_command(3.51)
    assert v["stalls"] == 1 and v["periods_without_cmd"] == round(1.51 / 0.05) - 1


def test_step_p99_over_the_window():
    m = DeadlineMonitor(0.05, window=100)
    for k in range(1, 201):
        m.on_command(0.01 * k, sent=0.01 * k, step_ms=float(k))
    # the last 100 steps (101..200): rank 0.99 x 99 = 98.01 -> 199 + 0.01 x (200 - 199)
    assert m.totals()["step_ms_p99"] == pytest.approx(199.01)


@pytest.mark.parametrize("kw,key", [({"control_period": 0.0}, "control_period"),
                                    ({"control_period": float("nan")}, "control_period"),
                                    ({"control_period": 0.05, "stall_periods": 0.5}, "stall_periods")])
def test_bad_deadline_parameters_are_refused(kw, key):
    with pytest.raises(ValueError, match=key):
        DeadlineMonitor(**kw)
