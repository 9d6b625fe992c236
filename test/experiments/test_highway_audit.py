"""The highway adapter of the collision audit on hand-built layouts (dry road, 10 m/s).

All three lanes blocked 8 m ahead: the inflated obstacles (2 + 1.5 m, centres 4 m apart) overlap across
the whole road, and braking from 10 m/s at the dry limit needs 10^2 / (2 * 3.59) = 13.9 m: no escape.
One obstacle 40 m ahead in the lane: braking (tau -4000 N m held) stops well before it, checked with
the world's own single-state step and failure test.
"""
import numpy as np

from plcbf_ros.experiments.audit import brute_force
from plcbf_ros.experiments.highway.audit import HighwayAdapter, two_stage_family
from plcbf_ros.scenarios.highway import HighwayWorld

N = 60


def world(obstacles):
    w = HighwayWorld(obstacles=np.array(obstacles, float), ice_radius=0.0)   # no ice: dry everywhere
    assert w.true_friction(w.x0) == 1.0
    return w


def test_blocked_road_has_no_escape():
    x0 = 5.0
    w = world([[x0 + 8.0 + 2.0, y, 0, 0, 0, 0, 2.0] for y in (-4.0, 0.0, 4.0)])
    fam = two_stage_family(w.dt)
    assert fam.size == 840
    assert not brute_force(HighwayAdapter(w, N, fam), w.x0, 0, N).any()


def test_braking_escapes_an_obstacle_far_ahead():
    w = world([[45.0, 0.0, 0, 0, 0, 0, 2.0]])
    fam = two_stage_family(w.dt)
    ok = brute_force(HighwayAdapter(w, N, fam), w.x0, 0, N)
    i = next(i for i in range(fam.size)
             if fam.describe(i) == "delta 0 deg, tau -4000 N m for 1.5 s, then delta 0 deg, tau -4000 N m")
    assert ok[i]
    x = w.x0.copy()                       # the same maneuver, one state at a time with the world's functions
    for j in range(N):
        x = w.step(x, np.array([8.0 * (0.0 - x[6]), 20.0 * (-4000.0 - x[7])]))
        assert w.failure(x, (j + 1) * w.dt) is None
    assert x[0] < 45.0 - 2.0 - 1.5 and x[5] < 1.0          # stopped short of the obstacle
    assert not ok.all()                   # full throttle straight on hits it
