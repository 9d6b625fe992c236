"""Property-based tests of every method's step (hypothesis): for ANY state, nominal and snapshot (NaN,
inf, 1e300, negative or huge radii, empty or full obstacle sets) the command is finite and inside the
input box, nothing raises, and the status matches the fault class of the input.

Bounded profile for CI (400 examples per method); ``HYPOTHESIS_PROFILE=long`` runs more.
"""
import os

import numpy as np
import pytest
from hypothesis import HealthCheck, given, settings
from hypothesis import strategies as st

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status

settings.register_profile("ci", max_examples=400, deadline=None, derandomize=True,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.register_profile("long", max_examples=5000, deadline=None,
                          suppress_health_check=[HealthCheck.too_slow, HealthCheck.function_scoped_fixture])
settings.load_profile(os.environ.get("HYPOTHESIS_PROFILE", "ci"))

SPECIAL = st.sampled_from([np.nan, np.inf, -np.inf, 1e300, -1e300, 1e-300, 0.0])
VALUE = st.one_of(st.floats(-50, 50, allow_nan=False), SPECIAL)
OBSTACLE = st.tuples(VALUE, VALUE, VALUE, VALUE, VALUE, VALUE, st.one_of(st.floats(-2, 5), SPECIAL))

METHODS = ["pl_cbf", "pcbf", "mps", "gatekeeper", "backup_cbf", "mi_mpc"]
_FILTERS = {}


def _filter(method):
    if method not in _FILTERS:
        ov = {"method": method}
        if method not in ("pl_cbf", "mi_mpc"):
            ov["backup_policy"] = "stop"
        if method == "gatekeeper":
            ov["nominal_policy"] = "nominal"
        if method == "mi_mpc":
            ov["mi_mpc_time_limit"] = 0.5
        _FILTERS[method] = load_filter("config/double_integrator.yaml", overrides=ov)
    return _FILTERS[method]


def _finite(v):
    return bool(np.all(np.isfinite(np.asarray(v, float))))


@pytest.mark.parametrize("method", METHODS)
@given(x=st.lists(VALUE, min_size=4, max_size=4), u_nom=st.lists(VALUE, min_size=2, max_size=2),
       obstacles=st.lists(OBSTACLE, min_size=0, max_size=10), friction=VALUE)
def test_any_input_gives_a_finite_command_in_the_box(method, x, u_nom, obstacles, friction):
    filt = _filter(method)
    obs = np.array(obstacles, float).reshape(-1, 7)
    snap = make_snapshot(obs, friction, filt.spec.max_obstacles, reference_position=np.nan_to_num(x[:2]))
    u, info = filt.step(np.array(x), snap, np.array(u_nom))
    lo, hi = np.asarray(filt.params.u_min), np.asarray(filt.params.u_max)
    assert u.shape == (2,) and _finite(u)
    assert np.all(u >= lo - 1e-12) and np.all(u <= hi + 1e-12)
    status = Status(int(info.status))
    kept = np.asarray(snap.obstacles)[np.asarray(snap.obstacle_mask)]        # what the filter was given
    if not _finite(x):
        assert status == Status.NONFINITE_STATE
        np.testing.assert_allclose(u, np.clip(np.asarray(filt.params.fallback_u), lo, hi))
    elif not np.isfinite(friction) or not _finite(kept):
        assert status == Status.NONFINITE_SNAPSHOT
    elif not _finite(u_nom):
        assert status == Status.NONFINITE_NOMINAL
    else:
        assert status in (Status.OK, Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE)
