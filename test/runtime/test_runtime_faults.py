"""The fault contract of FilterRuntime (docs/node.md "Fault behaviour") for the paths test_runtime.py leaves out:
stale friction, the WARN-level statuses (no certified policy: the largest H_T drives the QP; QP
infeasible: the selected policy's own control), and the guard that replaces a non-finite or misshapen
step output by the fallback command clipped to the input box. ROS-free; times are explicit seconds.

References are independent: the core filter step on the same inputs, and NumPy on its outputs.
"""
import numpy as np
import pytest

from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import LEVEL_ERROR, LEVEL_WARN, FilterRuntime, decision_values, mode_level

OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])        # heading at the disk: 'stop' is the safest policy
# 1.56 m from the centre (inflated radius 1.55 m), moving in at 0.2 m/s: no policy keeps H_T > 0, and
# the QP of the one with the largest H_T ('stop') is feasible.
X_UNCERTIFIED = np.array([-1.56, 0.3, 0.2, 0.0])
X_INSIDE = np.array([-0.5, 0.3, 1.0, -0.2])      # inside the disk: no policy's QP is feasible
U_NOM = np.array([0.5, 0.0])
BOX = np.array([0.5, 0.5])                       # the double integrator's |a_i| <= a_max


def _runtime(filt, t=10.0, friction_timeout=0.0, **kw):
    rt = FilterRuntime(filt, {"state": 0.5, "obstacles": 0.0, "friction": friction_timeout, "nominal": 0.5}, **kw)
    rt.on_state(X_NEAR, t)
    rt.on_obstacles(OBSTACLE, t)
    return rt


def _step(filt, x, u_nom, friction=1.0):
    return filt.step(x, make_snapshot(OBSTACLE, friction, filt.spec.max_obstacles), u_nom)


def _safest(filt, x, u_nom_slot):
    """The control of the policy with the largest H_T, the nominal slot holding ``u_nom_slot``."""
    _, info = _step(filt, x, u_nom_slot)
    return np.asarray(info.u_policy)[int(np.argmax(info.H))]


def test_stale_friction_never_received_then_aged_then_recovered(di_shipped):
    rt = _runtime(di_shipped, friction_timeout=0.3)
    d = rt.on_nominal(U_NOM, 10.0)
    assert d.status == Status.STALE_FRICTION and d.status.reason == "stale friction"
    assert d.detail == "friction never received (friction_timeout 0.3 s)"
    assert d.level == LEVEL_ERROR and d.fallback
    np.testing.assert_array_equal(d.u, _safest(di_shipped, X_NEAR, np.zeros(2)))
    rt.on_friction(0.8, 10.1)
    ok = rt.on_nominal(U_NOM, 10.2)
    assert ok.status == Status.OK
    np.testing.assert_array_equal(ok.u, _step(di_shipped, X_NEAR, U_NOM, friction=0.8)[0])
    rt.on_state(X_NEAR, 10.45)                               # the state stays fresh, the friction does not
    d = rt.on_nominal(U_NOM, 10.5)
    assert d.status == Status.STALE_FRICTION and "friction 0.400 s old (friction_timeout 0.3 s)" in d.detail
    assert rt.periodic(10.5)[1] == Status.STALE_FRICTION     # the status timer reports it too
    rt.on_friction(0.9, 10.55)
    assert rt.on_nominal(U_NOM, 10.6).status == Status.OK


def test_no_certified_policy_uses_the_largest_h_for_the_qp_at_warn_level(di_shipped):
    rt = _runtime(di_shipped)
    rt.on_state(X_UNCERTIFIED, 10.0)
    d = rt.on_nominal(U_NOM, 10.01)
    u_ref, info = _step(di_shipped, X_UNCERTIFIED, U_NOM)
    H = np.asarray(info.H)
    assert np.all(H <= 0) and np.sort(H)[-1] - np.sort(H)[-2] > 1e-3      # a unique largest H_T
    assert d.status == Status.NO_SAFE_POLICY and d.status.reason == "fallback: no safe policy"
    assert d.level == LEVEL_WARN and mode_level("filter", d.status) == LEVEL_WARN
    assert not d.fallback and int(d.info.selected) == int(np.argmax(H))
    np.testing.assert_array_equal(d.u, u_ref)
    v = decision_values(d, d.u, di_shipped.policy_names)
    assert v["qp_feasible"] is True and v["selected_policy"] == di_shipped.policy_names[int(np.argmax(H))]
    # the QP moved the command off both the nominal and the selected policy's own control
    assert np.linalg.norm(d.u - U_NOM) > 0.1
    assert np.linalg.norm(d.u - np.asarray(info.u_policy)[int(np.argmax(H))]) > 1e-3


def test_infeasible_qp_applies_the_selected_policy_at_warn_level(di_shipped):
    rt = _runtime(di_shipped)
    rt.on_state(X_INSIDE, 10.0)
    d = rt.on_nominal(U_NOM, 10.01)
    _, info = _step(di_shipped, X_INSIDE, U_NOM)
    assert d.status == Status.QP_INFEASIBLE and d.level == LEVEL_WARN and not d.fallback
    np.testing.assert_array_equal(d.u, np.asarray(info.u_policy)[int(info.selected)])
    assert decision_values(d, d.u, di_shipped.policy_names)["qp_feasible"] is False


@pytest.mark.parametrize("bad_u", [np.array([np.nan, 0.1]), np.array([np.inf, 0.0]), np.zeros(3)])
def test_a_bad_step_output_is_replaced_by_the_clipped_fallback_command(di_shipped, monkeypatch, bad_u):
    """A step that returns a non-finite or misshapen command (a method bug) never reaches the robot."""
    rt = _runtime(di_shipped, fallback_command=[2.0, -3.0])
    np.testing.assert_array_equal(rt.fallback_command, [0.5, -0.5])       # clipped to the input box
    real_step = di_shipped.step

    def broken(*args, **kwargs):
        _, info = real_step(*args, **kwargs)
        return bad_u, info

    monkeypatch.setattr(di_shipped, "step", broken)
    d = rt.on_nominal(U_NOM, 10.01)
    np.testing.assert_array_equal(d.u, [0.5, -0.5])
    assert np.all(np.abs(d.u) <= BOX)


def test_every_fallback_command_is_inside_the_box(di_shipped):
    """Fixed command beyond the box in both fallback modes and with no state: clipped, never raw."""
    for mode in ("command", "safest_policy"):
        rt = FilterRuntime(di_shipped, {"state": 0.5}, fallback_mode=mode, fallback_command=[-7.0, 0.25])
        d = rt.on_nominal(U_NOM, 1.0)                                   # no state yet: the fixed command
        assert d.status == Status.NO_STATE
        np.testing.assert_array_equal(d.u, [-0.5, 0.25])


@pytest.mark.parametrize("x, status", [(X_UNCERTIFIED, Status.NO_SAFE_POLICY), (X_INSIDE, Status.QP_INFEASIBLE)])
def test_the_log_line_of_a_filter_fallback_states_its_reason_once_and_names_the_policy(di_shipped, x, status):
    """The log says '<reason>: <detail>'; the step's detail must add to the reason, not repeat it."""
    from plcbf_ros.runtime import status_line

    rt = _runtime(di_shipped)
    rt.on_state(x, 10.0)
    d = rt.on_nominal(U_NOM, 10.01)
    _, info = _step(di_shipped, x, U_NOM)
    assert d.status == status == Status(int(info.status))
    line = status_line(d.status, d.detail)
    assert line.startswith(status.reason + ": ") and line.count(status.reason) == 1, line
    assert f"policy '{di_shipped.policy_names[int(info.selected)]}'" in line


def test_status_line_keeps_a_detail_that_already_starts_with_its_reason():
    from plcbf_ros.runtime import status_line

    assert status_line(Status.NO_STATE, "no state received yet") == "no state received yet"
    assert status_line(Status.QP_INFEASIBLE, "fallback: QP infeasible") == "fallback: QP infeasible"
    assert status_line(Status.STALE_STATE, "state is 0.6 s old") == "stale state: state is 0.6 s old"
