"""Bad and unusual nominal paths, count expansion errors, verify_step's report (quadrotor filter)."""
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.core.status import Status

CFG = Path(__file__).resolve().parents[2] / "test" / "data" / "quadrotor_reference_setup.yaml"   # one 2.3 m inflation
PATH = np.array([[10.0, 10.0], [30.0, 10.0]])


@pytest.fixture(scope="module")
def filt():
    return load_filter(CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4})


def _state(vx=2.0):
    x = np.zeros(12)
    x[0:2] = (12.0, 10.0)
    x[3] = vx
    return x


def test_three_column_path_is_the_planar_path(filt):
    snap = make_snapshot(None, 1.0, filt.spec.max_obstacles)
    u2, i2 = filt.step(_state(), snap, np.zeros(4), None, PATH)
    u3, i3 = filt.step(_state(), snap, np.zeros(4), None, np.c_[PATH, [5.0, 5.0]])
    np.testing.assert_array_equal(u2, u3)
    np.testing.assert_array_equal(np.asarray(i2.H), np.asarray(i3.H))


@pytest.mark.parametrize("bad", [np.zeros((2, 4)), np.zeros(5), [[1.0, 2.0, 3.0, 4.0, 5.0]]])
def test_malformed_path_is_an_error_naming_path(filt, bad):
    with pytest.raises(ValueError, match="path"):
        filt.step(_state(), make_snapshot(None, 1.0, filt.spec.max_obstacles), np.zeros(4), None, bad)


def test_non_finite_path_is_a_nominal_fault_with_a_finite_command(filt):
    path = PATH.copy()
    path[1, 0] = np.nan
    u, info = filt.step(_state(), make_snapshot(None, 1.0, filt.spec.max_obstacles), np.zeros(4), None, path)
    assert int(info.status) == int(Status.NONFINITE_NOMINAL)
    assert np.all(np.isfinite(u)) and np.all(np.abs(u) <= 10.0)


def test_single_waypoint_path_heads_for_it(filt):
    """prev = target: the waypoint nominal flies toward the point (not a stop at the start)."""
    x = np.zeros(12)
    x[0:2] = (0.0, 0.0)
    _, info = filt.step(x, make_snapshot(None, 1.0, filt.spec.max_obstacles), np.zeros(4), None, [[0.0, 20.0]])
    ro = filt.rollout_positions(info)[filt.policy_names.index("nominal")]
    assert ro[-1, 1] > 5.0 and abs(ro[-1, 0]) < 0.5          # moved along +y toward (0, 20)


@pytest.mark.parametrize("heading", [[0.0, 1.0], None, "north", True])
def test_count_with_a_non_numeric_heading_offset_names_the_key(heading):
    lib = [{"name": "h", "type": "heading", "count": 4, "params": {"heading": heading}}]
    with pytest.raises(ConfigError, match=r"library\[0\]\.params"):
        load_filter(CFG, overrides={"library": lib})


def test_verify_scale_is_reported(filt):
    """Free space, nominal inside the safe set: the QP leaves it and verify_step keeps it (scale 1);
    without verify_step the scale is 1 by definition."""
    u_nom = np.array([0.5, -0.5, 0.5, -0.5])
    u, info = filt.step(_state(), make_snapshot(None, 1.0, filt.spec.max_obstacles), u_nom, None, PATH)
    assert float(info.verify_scale) == 1.0 and np.allclose(u, u_nom)
    plain = load_filter(CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4, "verify_step": False})
    _, info2 = plain.step(_state(), make_snapshot(None, 1.0, plain.spec.max_obstacles), u_nom, None, PATH)
    assert float(info2.verify_scale) == 1.0
