"""moving_obstacle_margin: the QP's reserve from moving obstacles (methods/pl_cbf.py, analyze).

The rows a . u >= b (the QP's and the volumes') are built from the rollouts against the snapshot with
every moving obstacle's radius grown by the margin; certification (H_T > 0) keeps the true radii.
References: the unchanged filter (margin 0) on a snapshot grown by hand, its row solved by the
independent 2-D QP of test_filter.py."""
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.methods.pl_cbf import moving_margin_snapshot
from plcbf_ros.scenarios.double_integrator import GoToGoalPlanner

from test_filter import clipped_fraction, qp_on_segment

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


def test_certification_keeps_the_true_radii(filters):
    plain, margin = filters
    s = snap([[0.0, 0.0, 0.0, -0.3, 0.05, 0.0, 1.0], [2.0, 2.5, 0.0, 0.0, 0.0, 0.0, 0.8]])
    for x in states():
        _, a = plain.step(x, s, PLANNER.command(x))
        _, b = margin.step(x, s, PLANNER.command(x))
        for key in ("H", "safe", "u_policy", "rollouts"):
            np.testing.assert_array_equal(np.asarray(getattr(a, key)), np.asarray(getattr(b, key)), err_msg=key)


def test_rows_volumes_and_qp_are_those_against_the_grown_moving_obstacle(filters):
    """Moving obstacle ahead: LgH, LfH and the volumes equal the plain filter's on the hand-grown snapshot,
    the selection is the largest of those volumes among the policies certified with the TRUE radii, and the
    command is the QP (the independent 2-D solver of test_filter.py) of the selected row."""
    plain, margin = filters
    row = [0.0, 0.0, 0.0, -0.3, 0.05, 0.0, 1.0]
    grown_row = row[:6] + [row[6] + MARGIN]
    lo, hi = np.asarray(plain.params.u_min), np.asarray(plain.params.u_max)
    alphas, eps = np.asarray(plain.params.alphas), float(plain.params.barrier_margin)
    changed = 0
    for x in states():
        u_nom = PLANNER.command(x)
        u, info = margin.step(x, snap([row]), u_nom)
        u_plain, true = plain.step(x, snap([row]), u_nom)
        _, g = plain.step(x, snap([grown_row]), u_nom)
        for key in ("LgH", "LfH"):
            np.testing.assert_allclose(np.asarray(getattr(info, key)), np.asarray(getattr(g, key)), rtol=0,
                                       atol=1e-12, err_msg=key)
        A = np.asarray(g.LgH)
        B = -alphas * (np.asarray(g.H) - eps) - np.asarray(g.LfH)
        safe = np.asarray(true.H) > 0
        vol = [clipped_fraction(A[i], B[i], lo, hi) if safe[i] else 0.0 for i in range(len(safe))]
        np.testing.assert_allclose(np.asarray(info.volume), vol, rtol=0, atol=1e-9)
        sel = int(info.selected)
        if safe.any():
            best = max(vol)
            assert safe[sel] and vol[sel] >= best - 1e-9
        a, b = A[sel], B[sel]
        u_ref = qp_on_segment(u_nom, a, b, lo, hi)
        if u_ref is None:                                   # infeasible: the selected policy's own input
            u_ref = np.clip(np.asarray(info.u_policy)[sel], lo, hi)
        np.testing.assert_allclose(u, u_ref, rtol=0, atol=1e-9, err_msg=str(x))
        changed += np.linalg.norm(u - u_plain) > 1e-3
    assert changed >= 5, changed                            # the margin acts in these states


def test_an_obstacle_at_rest_gets_no_margin(filters):
    plain, margin = filters
    s = snap([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    for x in states():
        u_nom = PLANNER.command(x)
        np.testing.assert_allclose(margin.step(x, s, u_nom)[0], plain.step(x, s, u_nom)[0], rtol=0, atol=1e-12)


@pytest.mark.parametrize("bad,match", [({"moving_obstacle_margin": -0.1}, "moving_obstacle_margin"),
                                       ({"moving_obstacle_margin": 0.5, "cbf_condition": "continuous"},
                                        "sampled")])
def test_bad_settings_are_refused_by_name(bad, match):
    with pytest.raises((ConfigError, ValueError), match=match):
        load_filter(CONFIG, overrides=bad)
