"""The physical speed limit of a highway layout (experiments/highway/physical_limit.py) against hand
arguments and an independent NumPy integration of the same maneuvers.

Hand arguments (vehicle parameters of models/vehicle.py, m = 2500 kg, Fz_f = Fz_r = m g / 2):
  * No escape: the road all ice (mu = 0.25) and a wall of three radius-2 m obstacles across the lanes
    (y = -4, 0, 4: inflated by the 1.5 m vehicle they overlap and cover |y| <= 7.5 m, beyond the road's
    5.05 m), so an escape must stop short of it. The front tyre gives at most mu Fz_f; the rear at most
    sqrt(Fx^2 + Fy_max^2) = sqrt((mu Fz_r)^2 + 0.05 Fx^2) <= 1.025 mu Fz_r (gamma = 0.95, |Fx| <= mu Fz_r):
    any deceleration is <= 1.0125 mu g = 2.48 m/s^2. The wall is sensed at <= 30 m (surface), a collision
    is at < 1.5 m, so stopping must fit in 28.5 m: impossible from v with v^2 / (2 * 2.48) > 28.5, i.e.
    v > 11.9 m/s. At 10 m/s in-lane braking on ice (rear only, 0.25 * 4905 N = 1.23 m/s^2) needs 41 m
    as well: no grid speed from 10 m/s has an escape, the limit is None.
  * An escape: the same wall on a dry road at 12 m/s. Braking in lane (torque target -4000 N m): the
    torque rises at 8000 N m/s, full after 0.5 s; the car does not speed up meanwhile (torque <= 0),
    then decelerates at mu Fz_r tanh(4000 / (0.35 mu Fz_r)) / m = 3.59 m/s^2: it stops within
    12 * 0.5 + 12^2 / (2 * 3.59) = 26.1 m < 28.5 m.
"""
import math

import numpy as np
import pytest

from plcbf_ros.experiments.highway import physical_limit as pl
from plcbf_ros.scenarios.highway import HighwayWorld

WALL = np.array([[90.0, y, 0, 0, 0, 0, 2.0] for y in (-4.0, 0.0, 4.0)])
ALL_ICE = {"ice_center": (70.0, 0.0), "ice_radius": 1.0e4}
DRY = {"ice_radius": 0.0}


def test_reference_step_is_the_first_sensed_step():
    w = HighwayWorld(obstacles=np.zeros((0, 7)), **DRY)
    traj = pl.cruise(10.0, world_kw=DRY)
    assert np.allclose(traj[:, 5], 10.0) and np.allclose(traj[:, 1], 0.0)
    k = pl.reference_step(traj, np.array([[81.0, 0, 0, 0, 0, 0, 2.0]]), w)
    # surface distance 81 - 2 - px <= 30 first at px = 49 m (5 m + 0.5 m per step): step 88
    assert k == 88 and 49.0 - 1e-9 <= traj[k, 0] <= 49.0 + 1e-6


def test_reference_step_on_entering_ice_before_any_obstacle():
    w = HighwayWorld(obstacles=np.zeros((0, 7)))          # the scenario's ice: x >= 55 m on the centre line
    traj = pl.cruise(10.0)
    k = pl.reference_step(traj, np.array([[150.0, 0, 0, 0, 0, 0, 2.0]]), w)
    assert traj[k - 1, 0] < 55.0 <= traj[k, 0]


@pytest.mark.parametrize("search", ["grid", "bisect"])
def test_wall_on_ice_has_no_escape_at_any_speed(search):
    r = pl.physical_limit([WALL], grid=(10.0, 12.0, 14.0, 20.0), search=search, world_kw=ALL_ICE)
    assert r.limit == [None]
    assert all(e == 0 for e, _, _ in r.evaluated[0].values())


def test_wall_on_dry_road_braking_escapes_at_12():
    fam = pl.limit_family()
    r = pl.physical_limit([WALL], grid=(12.0,), search="grid", world_kw=DRY, family=fam)
    assert r.limit == [12.0]
    es = pl.EscapeSearch([WALL], world_kw=DRY, family=fam)
    i = next(i for i, row in enumerate(fam.rows)          # in-lane braking: lateral target 0, -4000 N m, both stages
             if row[0] == 1 and row[1] == 0 and row[3] == -4000 and row[5] == 0 and row[7] == -4000)
    ok = np.asarray(es.fn(es.start_state(0, 12.0)[None], es.obst, es.x_clear, fam.rows[i:i + 1]))
    assert ok.all()
    # over 2 s the same braking neither collides nor stops (V >= 12 - 3.59 * 2 = 4.8 m/s) nor passes the
    # wall: not an escape (the horizon's end must be at rest or past every obstacle)
    short = pl.EscapeSearch([WALL], world_kw=DRY, family=fam, horizon_s=2.0)
    assert not np.asarray(short.fn(short.start_state(0, 12.0)[None], short.obst, short.x_clear, fam.rows[i:i + 1])).any()


def _numpy_escapes(world, x0, obstacles, rows, steps):
    """The family's maneuvers one step at a time in NumPy: the audit adapter's true step (friction under
    each state, inputs clipped) and failure test, the lateral controller written out again here."""
    from plcbf_ros.experiments.highway.audit import HighwayAdapter

    ad = HighwayAdapter(world, steps)
    kind, s1, a1, t1, j1, s2, a2, t2 = rows.T
    X = np.repeat(x0[None], len(rows), axis=0)
    ok = np.ones(len(rows), bool)
    for j in range(steps):
        first = j < j1
        s, a, tau = np.where(first, s1, s2), np.where(first, a1, a2), np.where(first, t1, t2)
        py, psi, r, beta, V = X[:, 1], X[:, 2], X[:, 3], X[:, 4], X[:, 5]
        mu = ad._mu(X[:, :2])
        Vs = np.maximum(V, 1.0)
        a_y = np.clip(4.0 * (s - py) - 3.0 * V * np.sin(psi + beta), -a * mu * 9.81, a * mu * 9.81)
        r_des = a_y / Vs
        lateral = np.clip(2.8 * r_des / Vs + 0.3 * (r_des - r) - 0.2 * psi, -math.radians(20), math.radians(20))
        d_des = np.where(kind == 0, s, lateral)
        k_d = np.where(kind == 0, 8.0, 20.0)
        X = ad.step(X, np.stack([k_d * (d_des - X[:, 6]), 20.0 * (tau - X[:, 7])], axis=1))
        ok &= ~ad.violated(X, j + 1)
    x_clear = np.max(obstacles[:, 0] + obstacles[:, 6]) + world.robot_radius
    return ok & ((X[:, 5] <= 0.5) | (X[:, 0] >= x_clear))


def test_escapes_match_a_numpy_integration():
    from plcbf_ros.precision import enable_x64

    enable_x64()
    # two obstacles: centre lane and left lane (a seed 0 layout shape), 16 m/s on the scenario's ice
    lay = np.array([[81.2, 0.0, 0, 0, 0, 0, 2.0], [83.0, -4.0, 0, 0, 0, 0, 2.0]])
    fam = pl.limit_family()
    es = pl.EscapeSearch([lay], family=fam)
    x0 = es.start_state(0, 16.0)
    ok = np.asarray(es.fn(x0[None], es.obst, es.x_clear, fam.rows))[0]
    world = HighwayWorld(obstacles=lay)
    ref = _numpy_escapes(world, x0, lay, fam.rows, es.steps)
    assert 0 < ok.sum() < len(ok) // 10                   # a discriminating case: few escapes
    assert np.array_equal(ok, ref)


def test_cli_physical_limit_files(tmp_path):
    """plcbf-eval highway --physical-limit on seed 0's layout 0 (centre lane at 80.1 m, left lane at 76.7 m):
    physical_limit.json/.md; the limit is the definition's (the last grid speed before the first without
    an escape) of the counts it reports."""
    import json

    from plcbf_ros.experiments import cli

    assert cli.main(["highway", "--physical-limit", "--trials", "1", "--vref-grid", "18:20:1", "--limit-search", "grid",
                     "--out", str(tmp_path)]) == 0
    doc = json.loads((tmp_path / "physical_limit.json").read_text())
    assert doc["grid"] == [18.0, 19.0, 20.0] and doc["family_size"] == pl.limit_family().size
    row = doc["layouts"][0]
    counts = [row["evaluated"][f"{v:g}"]["escapes"] for v in doc["grid"]]
    expect = None
    for v, c in zip(doc["grid"], counts):
        if c == 0:
            break
        expect = v
    assert row["limit"] == expect and counts[0] > 0 and counts[-1] == 0       # escapes at 18, none at 20 m/s
    assert row["obstacles"][0][1] == 0.0 and abs(row["obstacles"][0][0] - 80.08) < 0.01
    md = (tmp_path / "physical_limit.md").read_text()
    assert f"| 0 | (80.1, 0), (76.7, 4) | {expect:g} | " in md
