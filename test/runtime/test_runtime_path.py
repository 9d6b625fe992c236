"""FilterRuntime and the nominal path (nominal_path -> SafetyFilter.step(..., path=...)), and the
obstacles left out of the snapshot, against a fake filter that records its calls (no JAX, no ROS)."""
import types

import numpy as np
import pytest

from plcbf_ros.core.status import Status
from plcbf_ros.runtime import FilterRuntime

PATH = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0]])
X = np.zeros(12)
U_NOM = np.array([0.5, -0.5, 0.25, 0.0])


class FakeFilter:
    """The slice of SafetyFilter that FilterRuntime uses; step() records what it was given."""

    def __init__(self, max_obstacles=4, max_path=16, raise_on_step=False):
        self.m = 4
        self.params = types.SimpleNamespace(u_min=-10.0 * np.ones(4), u_max=10.0 * np.ones(4))
        model = types.SimpleNamespace(position_indices=(0, 1))
        self.spec = types.SimpleNamespace(model=model, max_obstacles=max_obstacles, max_path=max_path)
        self.policy_names = ("heading_0", "nominal")
        self.calls = []
        self.raise_on_step = raise_on_step

    def step(self, x, snapshot, u_nom, plan=None, path=None):
        self.calls.append({"x": x, "snapshot": snapshot, "u_nom": u_nom, "plan": plan, "path": path})
        if self.raise_on_step and len(self.calls) == 1:
            raise RuntimeError("boom")
        info = types.SimpleNamespace(status=int(Status.OK), selected=1, H=np.array([0.5, 1.0]),
                                     u_policy=np.array([[1.0, 0.0, 0.0, 0.0], [0.0, 1.0, 0.0, 0.0]]))
        return np.asarray(u_nom, float), info


def _runtime(filt, nominal_timeout=0.3):
    rt = FilterRuntime(filt, {"state": 0.0, "obstacles": 0.0, "friction": 0.0, "nominal": nominal_timeout})
    rt.on_state(X, 1.0)
    return rt


def test_path_reaches_the_filter_step():
    filt = FakeFilter()
    rt = _runtime(filt)
    rt.on_path(PATH, 1.0)
    d = rt.on_nominal(U_NOM, 1.05)
    assert d.status == Status.OK
    np.testing.assert_array_equal(filt.calls[-1]["path"], PATH)
    assert d.path_points == 3


def test_without_a_path_the_filter_gets_none():
    filt = FakeFilter()
    d = _runtime(filt).on_nominal(U_NOM, 1.05)
    assert filt.calls[-1]["path"] is None
    assert d.path_points == 0


def test_newest_path_is_used():
    filt = FakeFilter()
    rt = _runtime(filt)
    rt.on_path(PATH[:2], 1.0)
    rt.on_path(PATH, 1.02)
    rt.on_nominal(U_NOM, 1.05)
    np.testing.assert_array_equal(filt.calls[-1]["path"], PATH)


def test_stale_path_is_dropped_like_the_plan():
    """A path older than nominal_timeout is not used (the waypoint policies then stop), the
    command is still filtered; a fresh path restores it."""
    filt = FakeFilter()
    rt = _runtime(filt, nominal_timeout=0.3)
    rt.on_path(PATH, 1.0)
    rt.on_plan(np.zeros((3, 4)), 1.0)
    rt.on_state(X, 1.35)
    d = rt.on_nominal(U_NOM, 1.35)
    assert d.status == Status.OK
    assert filt.calls[-1]["path"] is None and filt.calls[-1]["plan"] is None
    assert d.path_points == 0
    rt.on_path(PATH, 1.36)
    rt.on_nominal(U_NOM, 1.37)
    np.testing.assert_array_equal(filt.calls[-1]["path"], PATH)
    # no nominal timeout: any age is fine
    filt2 = FakeFilter()
    rt2 = _runtime(filt2, nominal_timeout=0.0)
    rt2.on_path(PATH, 1.0)
    rt2.on_state(X, 100.0)
    rt2.on_nominal(U_NOM, 100.0)
    np.testing.assert_array_equal(filt2.calls[-1]["path"], PATH)


def test_path_points_capped_at_max_path():
    filt = FakeFilter(max_path=2)
    rt = _runtime(filt)
    rt.on_path(PATH, 1.0)
    assert rt.on_nominal(U_NOM, 1.01).path_points == 2


def test_empty_path_is_no_path():
    filt = FakeFilter()
    rt = _runtime(filt)
    rt.on_path(np.zeros((0, 2)), 1.0)
    d = rt.on_nominal(U_NOM, 1.01)
    assert filt.calls[-1]["path"].shape == (0, 2)
    assert d.path_points == 0


def test_wrong_path_width_is_refused():
    with pytest.raises(ValueError, match="path"):
        _runtime(FakeFilter()).on_path(np.zeros((3, 4)), 1.0)
    with pytest.raises(ValueError, match="path"):
        _runtime(FakeFilter()).on_path(np.zeros(6), 1.0)


def test_three_column_path_keeps_the_planar_positions():
    filt = FakeFilter()
    rt = _runtime(filt)
    rt.on_path(np.c_[PATH, np.ones(len(PATH))], 1.0)
    np.testing.assert_array_equal(rt.inputs["path"].value, PATH)


def test_safest_policy_fallback_sees_the_fresh_path():
    filt = FakeFilter()
    rt = FilterRuntime(filt, {"state": 0.1, "nominal": 0.3})
    rt.on_state(X, 1.0)
    rt.on_path(PATH, 1.15)
    d = rt.on_nominal(U_NOM, 1.2)                     # state 0.2 s old: stale, fallback
    assert d.status == Status.STALE_STATE
    np.testing.assert_array_equal(filt.calls[-1]["path"], PATH)
    np.testing.assert_array_equal(d.u, [0.0, 1.0, 0.0, 0.0])   # the policy with the largest H
    assert d.path_points == 3


def test_internal_error_fallback_keeps_the_path():
    filt = FakeFilter(raise_on_step=True)
    rt = _runtime(filt)
    rt.on_path(PATH, 1.0)
    d = rt.on_nominal(U_NOM, 1.01)
    assert d.status == Status.INTERNAL_ERROR
    assert len(filt.calls) == 2
    np.testing.assert_array_equal(filt.calls[-1]["path"], PATH)


@pytest.mark.parametrize("count, dropped", [(0, 0), (3, 0), (4, 0), (7, 3)])
def test_obstacles_dropped(count, dropped):
    filt = FakeFilter(max_obstacles=4)
    rt = _runtime(filt)
    obs = np.zeros((count, 7))
    obs[:, 0] = np.arange(count) * 10.0        # the nearest first
    obs[:, 6] = 1.0
    rt.on_obstacles(obs, 1.0)
    d = rt.on_nominal(U_NOM, 1.01)
    assert d.obstacles_dropped == dropped
    snap = filt.calls[-1]["snapshot"]
    assert int(np.sum(snap.obstacle_mask)) == min(count, 4)
    # the nearest are kept
    np.testing.assert_array_equal(np.sort(snap.obstacles[snap.obstacle_mask, 0]), obs[: min(count, 4), 0])
