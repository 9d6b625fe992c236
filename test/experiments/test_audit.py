"""The collision audit's brute force and classification on hand-built warehouse geometry.

A ring of 12 obstacles (radius 2.4 m, centres 9 m from the robot, closing in at 3 m/s) around a robot
hovering at (50, 50): neighbouring inflated disks (2.4 + 1.0 m) overlap on the ring's circle while
2 d sin(pi / 12) < 6.8 m, i.e. for every d < 13.1 m, so the robot can never cross the ring, and the disk
left inside it vanishes at d = 3.4 m (t = 1.87 s, within the 4 s horizon): no escape exists. With the
three obstacles at -30, 0 and 30 deg removed, flying out along +x is an escape (checked below with the
world's own single-state step and clearance, not the audit's batched ones).
"""
import numpy as np
import pytest

from plcbf_ros.experiments.audit import TrialRecord, audit_trial, brute_force
from plcbf_ros.experiments.quadrotor.audit import MANEUVER_GAINS, QuadrotorAdapter, two_stage_family
from plcbf_ros.scenarios.quadrotor import WarehouseWorld, accel_to_input_np

CENTRE = np.array([50.0, 50.0])
N = 80


def small_family(dt):
    """A sub-family of the documented one (fewer headings, speeds and switch times) to keep the tests short;
    it contains the hand-picked escape."""
    return two_stage_family(dt, headings1=8, speeds1=(2.0, 5.0), switch_s=(1.0, 2.0), headings2=8, speeds2=(4.5,))


def ring_world(gap: bool) -> WarehouseWorld:
    rows = []
    for i in range(12):
        a = np.radians(30.0 * i)
        if gap and i in (0, 1, 11):
            continue
        e = np.array([np.cos(a), np.sin(a)])
        p, v = CENTRE + 9.0 * e, -3.0 * e
        rows.append([p[0], p[1], 0.0, v[0], v[1], 0.0, 2.4])
    w = WarehouseWorld(dynamic=np.array(rows))
    w.static = np.zeros((0, 7))          # no pillars: only the ring
    w.x0 = np.zeros(12)
    w.x0[:2] = CENTRE
    return w


def scalar_escape(world, v1, h1, t1, v2, h2, steps=N) -> bool:
    """A maneuver flown with the world's own step and clearance, one state at a time."""
    g = {**MANEUVER_GAINS, "z_ref": 0.0}
    x = world.x0.copy()
    for j in range(steps):
        vd = (v1 * np.array([np.cos(h1), np.sin(h1)]) if j < round(t1 / world.dt)
              else v2 * np.array([np.cos(h2), np.sin(h2)]))
        x = world.step(x, accel_to_input_np(x, g["kp_v"] * (vd - x[3:5]), g))
        if world.clearance(x, (j + 1) * world.dt) < 0:
            return False
    return True


def test_closed_ring_has_no_escape():
    w = ring_world(gap=False)
    assert two_stage_family(w.dt).size == 121 * 4 * 49          # the documented family
    ok = brute_force(QuadrotorAdapter(w, N, small_family(w.dt)), w.x0, 0, N)
    assert ok.size == 17 * 2 * 9 and not ok.any()
    assert not scalar_escape(w, 5.0, 0.0, 2.0, 4.5, 0.0)


def test_ring_with_a_gap_has_the_known_escape():
    w = ring_world(gap=True)
    fam = small_family(w.dt)
    ok = brute_force(QuadrotorAdapter(w, N, fam), w.x0, 0, N)
    # the hand-picked escape (5 m/s along +x, then 4.5 m/s along +x) is flown with the world's own functions
    assert scalar_escape(w, 5.0, 0.0, 2.0, 4.5, 0.0)
    i = next(i for i in range(fam.size) if fam.describe(i) == "5 m/s at 0 deg for 2 s, then 4.5 m/s at 0 deg")
    assert ok[i]
    # a sample of what the brute force accepted and rejected agrees with the single-state simulation
    found = np.flatnonzero(ok)
    assert 0 < len(found) < fam.size
    rng = np.random.default_rng(0)
    for j in list(rng.choice(found, 8)) + list(rng.choice(np.flatnonzero(~ok), 8)):
        v1, h1, t1, v2, h2 = _params(fam.describe(int(j)))
        assert scalar_escape(w, v1, h1, t1, v2, h2) == bool(ok[j]), fam.describe(int(j))


def _params(d):
    a, b = d.split(", then ")
    v1, rest = a.split(" m/s at ")
    h1, t1 = rest.split(" deg for ")
    v2, h2 = b.split(" m/s at ")
    return float(v1), np.radians(float(h1)), float(t1.rstrip(" s")), float(v2), np.radians(float(h2.rstrip(" deg")))


def _record(world, library_escapes: bool):
    """The robot hovers at the centre until the ring hits it (state 38), certified for steps 0..4;
    the library's rollouts: hover (collides), and, when library_escapes, the flight out along +x."""
    T = 38
    states = np.repeat(world.x0[None], T + 1, axis=0)
    assert world.clearance(states[T], T * world.dt) < 0 <= world.clearance(states[T - 1], (T - 1) * world.dt)
    H = np.where(np.arange(T)[:, None] < 5, 0.5, -0.2) * np.ones((T, 2))
    hover = np.repeat(CENTRE[None], N + 1, axis=0)
    fly = hover.copy()
    if library_escapes:
        g = {**MANEUVER_GAINS, "z_ref": 0.0}
        x = world.x0.copy()
        for j in range(N):
            x = world.step(x, accel_to_input_np(x, g["kp_v"] * (np.array([5.0, 0.0]) - x[3:5]), g))
            fly[j + 1] = x[:2]
    rollouts = {k: np.stack([hover, fly]) for k in range(T)}       # rollouts from the hovering state
    return TrialRecord("t", states, np.zeros(T, int), H, ("hover", "out"), rollouts, "collision")


@pytest.mark.parametrize("gap,library_escapes,cls", [(False, False, "unavoidable"), (True, False, "library"),
                                                     (True, True, "filter")])
def test_audit_classifies_the_constructed_failures(gap, library_escapes, cls):
    w = ring_world(gap)
    a = audit_trial(QuadrotorAdapter(w, N, small_family(w.dt)), _record(w, library_escapes))
    assert a["class"] == cls
    assert (a["impact_step"], a["last_certified_step"], a["trigger_step"], a["uncertified_before_impact"]) == \
        (38, 4, 5, 33)
    assert a["first_sensed_step"] == 0 and a["hit"].startswith("dynamic")
    assert a["library"]["trigger"]["collision_free"] == (["out"] if library_escapes else [])
    assert (a["escape"]["sensed"]["escapes"] > 0) == gap


def test_cli_plumbing_without_failures(tmp_path, capsys):
    """`plcbf-eval quadrotor --audit` and `plcbf-eval audit --failed` on trials that do not fail in 10 steps:
    the files are written and empty of failures (a real failure: docs/results/table2_audit.md)."""
    import json

    from plcbf_ros.experiments.cli import main

    assert main(["quadrotor", "--batched", "--policies", "4", "--baselines", "", "--trials", "1", "--steps", "10",
                 "--audit", "--out", str(tmp_path / "q")]) == 0
    assert (tmp_path / "q" / "audit.md").read_text() == "No failed trial.\n"
    assert json.loads((tmp_path / "q" / "audit.json").read_text()) == []
    assert main(["audit", "quadrotor", "--row", "PL-CBF:P=4", "--failed", "0", "--steps", "10",
                 "--out", str(tmp_path / "a")]) == 0
    data = json.loads((tmp_path / "a" / "audit.json").read_text())
    assert data["failed"] == [0] and data["failures"] == [] and data["counts"] == {c: 0 for c in
                                                                                   ("unavoidable", "library", "filter")}
    assert "trial 0: no failure on the rerun, skipped" in capsys.readouterr().out
