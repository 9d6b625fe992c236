"""The kinematic unicycle (models/unicycle.py) against its equations, and its filter in closed loop."""
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.models import make_model

CONFIG = "config/unicycle.yaml"


def test_dynamics_match_the_equations():
    m = make_model("unicycle")
    rng = np.random.default_rng(3)
    for _ in range(5):
        x, u = rng.normal(size=3), rng.normal(size=2)
        expected = [u[0] * np.cos(x[2]), u[0] * np.sin(x[2]), u[1]]
        np.testing.assert_allclose(np.asarray(m.xdot(x, u, None)), expected, atol=1e-12)
    assert m.u_min == (-0.3, -1.5) and m.u_max == (1.0, 1.5)
    with pytest.raises(ValueError, match="v_min <= 0"):
        make_model("unicycle", v_min=0.2)


def _simulate(filt, x, obstacle, u_nom, steps):
    """Exact unicycle integration (arcs) of the filtered command; returns the smallest clearance."""
    snap = make_snapshot(obstacle, 1.0, filt.spec.max_obstacles)
    R = obstacle[0, 6] + float(np.asarray(filt.params.constraints.robot_radius))
    dt, best = filt.spec.dt, np.inf
    for _ in range(steps):
        u, info = filt.step(x, snap, u_nom)
        v, w = u
        if abs(w) < 1e-9:
            x = x + np.array([v * dt * np.cos(x[2]), v * dt * np.sin(x[2]), 0.0])
        else:
            th = x[2] + w * dt
            x = np.array([x[0] + v / w * (np.sin(th) - np.sin(x[2])), x[1] - v / w * (np.cos(th) - np.cos(x[2])), th])
        best = min(best, np.hypot(x[0] - obstacle[0, 0], x[1] - obstacle[0, 1]) - R)
    return x, best, info


@pytest.mark.parametrize("y0", [0.0, 0.3, -0.6])
def test_filtered_base_never_touches_the_obstacle(y0):
    filt = load_filter(CONFIG)
    obstacle = np.array([[3.0, 0.0, 0, 0, 0, 0, 0.5]])
    x, best, info = _simulate(filt, np.array([0.0, y0, 0.0]), obstacle, np.array([1.0, 0.0]), 120)
    assert best >= -1e-6
    assert int(info.status) == 0


def test_policies_read_their_parameters():
    filt = load_filter(CONFIG)
    _, info = filt.step(np.array([0.0, 0.0, 0.3]), filt.empty_snapshot(), np.array([0.4, 0.1]))
    pol = dict(zip(filt.policy_names, np.asarray(info.u_policy)))
    np.testing.assert_allclose(pol["stop"], [0.0, 0.0])
    np.testing.assert_allclose(pol["left"], [0.3, 1.0])
    np.testing.assert_allclose(pol["right"], [0.3, -1.0])
    np.testing.assert_allclose(pol["nominal"], [0.4, 0.1])


def test_unknown_arc_parameter_names_the_policy(tmp_path):
    lib = tmp_path / "lib.yaml"
    lib.write_text("policies:\n  - {name: wide, type: arc, params: {v: 0.3, omega: 1.0, radius: 2}}\n")
    with pytest.raises(ConfigError, match=r"policies\[0\]\.params\.radius: unknown parameter for type .arc."):
        load_filter(CONFIG, overrides={"library_file": str(lib)})
