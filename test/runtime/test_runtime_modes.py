"""FilterRuntime modes (filter / shadow / pass_through) and state-age compensation, without ROS."""
import numpy as np
import pytest

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import LEVEL_OK, LEVEL_WARN, FilterRuntime, decision_values, mode_level

OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])       # heading at the obstacle: the filter intervenes
U_NOM = np.array([0.5, 0.0])
TIMEOUTS = {"state": 0.5, "obstacles": 0.0, "friction": 0.0, "nominal": 0.5}


def _rt(filt, **kw):
    rt = FilterRuntime(filt, dict(TIMEOUTS), **kw)
    rt.on_obstacles(OBSTACLE, 0.0)
    return rt


def _filtered(filt, x=X_NEAR):
    return filt.step(x, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles), U_NOM)[0]


def test_shadow_applies_the_nominal_and_reports_the_filtered_command(di_shipped):
    rt = _rt(di_shipped, mode="shadow")
    rt.on_state(X_NEAR, 1.0)
    d = rt.on_nominal(U_NOM, 1.0)
    ref = _filtered(di_shipped)
    assert np.linalg.norm(ref - U_NOM) > 1e-3                 # the filter would intervene here
    np.testing.assert_array_equal(d.u, U_NOM)
    np.testing.assert_allclose(d.shadow_u, ref, atol=1e-12)
    v = decision_values(d, d.u, di_shipped.policy_names)
    assert v["mode"] == "shadow" and v["shadow_intervening"] is True and v["intervening"] is False
    assert mode_level("shadow", d.status) == LEVEL_WARN and mode_level("filter", Status.OK) == LEVEL_OK


def test_pass_through_forwards_the_nominal_but_never_a_fault(di_shipped):
    rt = _rt(di_shipped, mode="pass_through")
    rt.on_state(X_NEAR, 1.0)
    d = rt.on_nominal(U_NOM, 1.0)
    np.testing.assert_array_equal(d.u, U_NOM)
    assert d.status == Status.OK and d.info is None
    assert decision_values(d, d.u, di_shipped.policy_names)["selected_policy"] == "n/a"
    bad = rt.on_nominal(None, 1.1)                            # unusable nominal: the fallback, not NaN
    assert bad.fallback and np.all(np.isfinite(bad.u))
    stale = rt.on_nominal(U_NOM, 5.0)                         # state 4 s old: the fallback in every mode
    assert stale.status == Status.STALE_STATE and stale.fallback


def test_filter_mode_is_the_plain_filter(di_shipped):
    rt = _rt(di_shipped)
    rt.on_state(X_NEAR, 1.0)
    d = rt.on_nominal(U_NOM, 1.0)
    np.testing.assert_allclose(d.u, _filtered(di_shipped), atol=1e-12)
    assert d.shadow_u is None and d.mode == "filter"


def test_state_age_prediction_filters_the_advanced_state(di_shipped):
    rt = _rt(di_shipped, predict_state=True)
    rt.on_state(X_NEAR, 2.0)
    first = rt.on_nominal(U_NOM, 2.0)                         # unstamped: no age, nothing predicted
    assert first.state_age is None and not first.predicted
    rt.on_state(X_NEAR, 3.0, stamp=2.8)                       # a message 0.2 s old on arrival
    d = rt.on_nominal(U_NOM, 3.0)
    assert d.state_age == pytest.approx(0.2) and d.predicted
    u_held, age = first.u, 0.2
    x_pred = np.concatenate([X_NEAR[:2] + X_NEAR[2:] * age + 0.5 * u_held * age ** 2, X_NEAR[2:] + u_held * age])
    np.testing.assert_allclose(d.u, _filtered(di_shipped, x_pred), atol=1e-9)
    # an age beyond state_timeout is bounded by it (0.5 s): the state is advanced by 0.5 s, not 1 s
    rt2 = _rt(di_shipped, predict_state=True)
    rt2.on_state(X_NEAR, 1.0)
    held = rt2.on_nominal(U_NOM, 1.0).u
    rt2.on_state(X_NEAR, 2.0, stamp=1.0)
    d2 = rt2.on_nominal(U_NOM, 2.0)
    assert d2.predicted and d2.state_age == pytest.approx(1.0)
    x_half = np.concatenate([X_NEAR[:2] + X_NEAR[2:] * 0.5 + 0.5 * held * 0.25, X_NEAR[2:] + held * 0.5])
    np.testing.assert_allclose(d2.u, _filtered(di_shipped, x_half), atol=1e-9)


def test_unknown_mode_is_an_error(di_shipped):
    with pytest.raises(ValueError, match="mode: unknown 'off'"):
        FilterRuntime(di_shipped, dict(TIMEOUTS), mode="off")
