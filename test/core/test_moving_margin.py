"""moving_obstacle_margin: every moving obstacle's radius grown by the margin (methods/pl_cbf.py,
moving_margin_snapshot), in certification, the rows and the QP alike; rows at rest keep theirs.

References: H_T by hand for a robot at rest, and the unchanged filter (margin 0) on a snapshot grown by
hand, whose rows and command test_filter.py checks against an independent QP and volume."""
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.methods.pl_cbf import moving_margin_snapshot
from plcbf_ros.scenarios.double_integrator import GoToGoalPlanner

CONFIG = "config/double_integrator.yaml"
MARGIN = 0.4
PLANNER = GoToGoalPlanner()


@pytest.fixture(scope="module")
def filters():
    return load_filter(CONFIG), load_filter(CONFIG, overrides={"moving_obstacle_margin": MARGIN})


def snap(rows):
    return make_snapshot(rows, 1.0, max_obstacles=8)


def states():
    """Approaching an obstacle near the origin from the left: offsets, speeds and headings."""
    return [np.array([px, py, vx, vy]) for px in (-4.0, -3.2, -2.6) for py in (-0.6, 0.0, 0.4)
            for vx, vy in ((0.6, 0.0), (1.0, 0.2), (0.8, -0.2))]


def test_the_snapshot_grows_the_moving_rows_only():
    rows = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0],        # at rest: kept
                     [3.0, 1.0, 0.0, -0.5, 0.0, 0.0, 0.8],       # moving in x
                     [5.0, 2.0, 0.0, 0.0, 0.0, 1e-3, 0.3]])      # moving in z only
    grown = moving_margin_snapshot(snap(rows), 0.25)
    np.testing.assert_array_equal(np.asarray(grown.obstacles)[:3, 6], [1.0, 1.05, 0.55])
    np.testing.assert_array_equal(np.asarray(grown.obstacles)[:, :6], np.asarray(snap(rows).obstacles)[:, :6])


def test_hand_worked_H_of_the_stop_policy_at_rest(filters):
    """At rest, 'stop' stays put: H_T = min over its rollout = the clearance now. A moving obstacle 3 m
    away (radius 1) moving away at 0.5 m/s and a pillar 4 m away (radius 1), robot radius 0.55:
    without the margin H = min(3 - 1.55, 4 - 1.55) = 1.45, with 0.4 on the moving one 1.05."""
    plain, margin = filters
    rows = [[3.0, 0.0, 0.0, 0.5, 0.0, 0.0, 1.0], [0.0, -4.0, 0.0, 0.0, 0.0, 0.0, 1.0]]
    stop = list(plain.spec.library.names).index("stop")
    x = np.zeros(4)
    for filt, want in ((plain, 1.45), (margin, 1.05)):
        _, info = filt.step(x, snap(rows), np.zeros(2))
        np.testing.assert_allclose(np.asarray(info.H)[stop], want, rtol=0, atol=1e-12)
    rows[0][3] = 0.0                                           # the same obstacle at rest: no margin
    _, info = margin.step(x, snap(rows), np.zeros(2))
    np.testing.assert_allclose(np.asarray(info.H)[stop], 1.45, rtol=0, atol=1e-12)


def test_everything_is_the_plain_filter_on_the_grown_snapshot(filters):
    """A moving obstacle ahead and a pillar: H, rows, volumes, selection and command equal the plain
    filter's with the moving obstacle's radius grown by hand, and the margin changes the command."""
    plain, margin = filters
    rows = [[0.0, 0.0, 0.0, -0.3, 0.05, 0.0, 1.0], [2.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.8]]
    grown = [rows[0][:6] + [rows[0][6] + MARGIN], rows[1]]
    changed = 0
    for x in states():
        u_nom = PLANNER.command(x)
        u, info = margin.step(x, snap(rows), u_nom)
        u_ref, ref = plain.step(x, snap(grown), u_nom)
        for key in ("H", "LgH", "LfH", "volume", "selected", "status"):
            np.testing.assert_allclose(np.asarray(getattr(info, key)), np.asarray(getattr(ref, key)), rtol=0,
                                       atol=1e-12, err_msg=key)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-12)
        changed += np.linalg.norm(u - plain.step(x, snap(rows), u_nom)[0]) > 1e-3
    assert changed >= 5, changed


def test_an_obstacle_at_rest_gets_no_margin(filters):
    plain, margin = filters
    s = snap([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    for x in states():
        u_nom = PLANNER.command(x)
        np.testing.assert_allclose(margin.step(x, s, u_nom)[0], plain.step(x, s, u_nom)[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("value", [-0.1, float("nan")])
def test_bad_values_are_refused_by_name(value):
    with pytest.raises((ConfigError, ValueError), match="moving_obstacle_margin"):
        load_filter(CONFIG, overrides={"moving_obstacle_margin": value})


def np_clearance(rollouts, rows, robot_r, dt):
    """(P,) min over each rollout (P, K, >= 2) of ||p - c(t)|| - r - robot_r for rows moving at constant velocity."""
    t = np.arange(rollouts.shape[1]) * dt
    out = np.full(rollouts.shape[0], np.inf)
    for row in rows:
        c = np.asarray(row[:2])[None, :] + t[:, None] * np.asarray(row[3:5])[None, :]
        d = np.hypot(*(rollouts[:, :, :2] - c[None]).transpose(2, 0, 1)) - row[6] - robot_r
        out = np.minimum(out, d.min(axis=1))
    return out


def test_with_nothing_certified_the_policy_with_the_most_clearance_as_given_is_taken(filters):
    """Nothing certified: the choice is the largest H_T against the obstacles as given (NumPy, from the
    reported rollouts), not against the grown ones, which would prefer a policy heading into the pillar."""
    plain, margin = filters
    R, dt = float(plain.params.constraints.robot_radius), plain.spec.dt
    pillar = [0.0, 1.75, 0.0, 0.0, 0.0, 0.0, 1.0]
    uncertified = differs = 0
    for py in np.linspace(-0.2, 0.3, 6):
        for vx in (0.4, 0.8):
            mover = [0.9, py - 1.2, 0.0, -0.6, 0.0, 0.0, 0.6]
            rows = [pillar, mover]
            x = np.array([-0.8, py, vx, 0.0])
            _, info = margin.step(x, snap(rows), PLANNER.command(x))
            H = np.asarray(info.H)
            if np.any(H > 0):
                continue
            uncertified += 1
            clear = np_clearance(np.asarray(info.rollouts), rows, R, dt)
            assert int(info.selected) == int(np.argmax(clear)), (x, clear, H)
            differs += int(np.argmax(clear)) != int(np.argmax(H))
    assert uncertified >= 3 and differs >= 1, (uncertified, differs)
