"""Highway with black ice (plcbf_ros/scenarios/highway.py): layout sampling, sensing, friction,
failure reasons, the stopping-distance argument of the module docstring, and closed loops with the
shipped PL-CBF filter + MPCC (paper Sec. VI-B)."""
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.config import load_filter, load_library_entries
from plcbf_ros.core.registry import POLICY_TYPES, PolicyContext
from plcbf_ros.models.vehicle import VehicleParams
from plcbf_ros.experiments.trials import count_fallbacks
from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.highway import HighwayWorld, sample_layout
from plcbf_ros.scenarios.mpcc import MPCCPlanner

REPO = Path(__file__).resolve().parents[2]
CFG = REPO / "config" / "highway.yaml"
P = VehicleParams()
STEPS = 280


def _obs(x, y, r=2.0):
    return [x, y, 0, 0, 0, 0, r]


# -- (1) layouts ------------------------------------------------------------------------------
def test_layout_sampling_follows_reference():
    """The research code's distribution (scenarios.highway.sample_layout docstring)."""
    n, single_centre, singles, two, second_left = 4000, 0, 0, 0, 0
    for s in range(n):
        L = sample_layout(np.random.default_rng([0, s]))
        assert L.shape in ((1, 7), (2, 7)), L.shape
        assert np.all(L[:, 6] == 2.0)
        assert np.all(L[:, 2:6] == 0.0)
        assert set(L[:, 1]) <= {-4.0, 0.0, 4.0}
        assert len(set(L[:, 1])) == len(L), L                 # distinct lanes
        assert 79.0 <= L[0, 0] <= 83.0
        if len(L) == 2:
            two += 1
            assert L[0, 1] == 0.0                              # with two, the first is in the centre lane
            assert L[1, 1] in (-4.0, 4.0)
            second_left += L[1, 1] == 4.0
            dx = L[1, 0] - L[0, 0]
            assert -3.5 <= dx <= 2.0 and abs(dx) >= 0.8, dx
        else:
            singles += 1
            single_centre += L[0, 1] == 0.0
    assert abs(two / n - 0.5) < 0.03, two / n
    assert abs(single_centre / singles - 0.7) < 0.03, single_centre / singles
    assert abs(second_left / two - 0.7) < 0.03, second_left / two


def test_layout_is_seeded():
    a = sample_layout(np.random.default_rng([0, 5]))
    b = sample_layout(np.random.default_rng([0, 5]))
    assert np.array_equal(a, b)


# -- (2) sensing, friction, failures -------------------------------------------------------------
def test_visible_obstacles_within_sensing_range():
    w = HighwayWorld(obstacles=np.array([_obs(41.9, 0.0), _obs(42.1, 0.0), _obs(10.0, 4.0), _obs(-30.0, 0.0)]))
    x = np.array([10.0, 0, 0, 0, 0, 10.0, 0, 0])
    vis = w.visible_obstacles(x)
    # surfaces at 29.9, 30.1, 2.0 and 38 m
    assert sorted(vis[:, 0].tolist()) == [10.0, 41.9]
    w2 = HighwayWorld(obstacles=np.zeros((0, 7)))
    assert w2.visible_obstacles(x).shape == (0, 7) and w2.clearance(x) == math.inf and w2.failure(x) is None


def test_friction_ice_circle():
    w = HighwayWorld()
    for (px, py), mu in [((70, 0), 0.25), ((56, 0), 0.25), ((84.9, 0), 0.25), ((70, 5.0), 0.25),
                         ((54.9, 0), 1.0), ((85.1, 0), 1.0), ((59, 11), 1.0), ((5, 0), 1.0), ((200, 0), 1.0)]:
        x = np.array([px, py, 0, 0, 0, 10.0, 0, 0])
        assert w.friction(x) == mu, (px, py)


def test_failure_reasons():
    w = HighwayWorld()                                        # obstacle at (81, 0), r = 2; vehicle r = 1.5

    def st(px=5.0, py=0.0, r=0.0, beta=0.0):
        return np.array([px, py, 0, r, beta, 10.0, 0, 0])

    assert w.failure(st()) is None
    assert w.failure(st(px=81 - 3.49)) == "collision"
    assert w.failure(st(px=81 - 3.51)) is None
    assert w.failure(st(px=81, py=3.51)) is None
    assert w.failure(st(py=5.04)) is None and w.failure(st(py=-5.04)) is None
    assert w.failure(st(py=5.06)) == "off_road" and w.failure(st(py=-5.06)) == "off_road"
    assert w.failure(st(beta=math.radians(44.9))) is None
    assert w.failure(st(beta=math.radians(45.1))) == "loss_of_control"
    assert w.failure(st(beta=-math.radians(45.1))) == "loss_of_control"
    assert w.failure(st(r=1.99)) is None
    assert w.failure(st(r=2.01)) == "loss_of_control" and w.failure(st(r=-2.01)) == "loss_of_control"


# -- (3) stopping distances (module docstring arithmetic) -------------------------------------------
def _stopping_distance(mu):
    ptype = POLICY_TYPES["brake"]
    params = {k: jnp.asarray(v) for k, v in ptype.defaults.items()}
    u_max = jnp.array([P.delta_rate_max, P.tau_rate_max])
    ctx = PolicyContext(u_min=-u_max, u_max=u_max, u_nom=jnp.zeros(2), plan=jnp.zeros((1, 2)),
                        plan_len=jnp.asarray(0), has_plan=jnp.asarray(False), mu=jnp.asarray(mu))
    w = HighwayWorld(obstacles=np.zeros((0, 7)), mu_dry=mu, mu_ice=mu)
    x = np.array(w.x0, float)
    for k in range(400):
        x = w.step(x, np.asarray(ptype.fn(jnp.asarray(x), k, params, ctx)))
        if x[5] == 0.0:
            return x[0] - w.x0[0], k
    raise AssertionError("did not stop in 20 s")


def test_stopping_distance_ice_vs_dry():
    d_ice, _ = _stopping_distance(0.25)
    d_dry, _ = _stopping_distance(1.0)
    assert d_ice > 30.0 + 3.5, d_ice         # first seen 30 m ahead on ice: braking alone cannot avoid it
    assert d_dry < 30.0 - 3.5, d_dry         # on dry asphalt it can
    assert 40.8 < d_ice < 40.8 + 10.0 * 0.5  # 10^2 / (2 * 1.225) + at most the 0.5 s torque ramp
    assert 13.9 < d_dry < 13.9 + 10.0 * 0.5


# -- (4) closed loop: PL-CBF + MPCC vs MPCC alone ---------------------------------------------------
LAYOUTS = {
    "default": None,
    "seed0_0": lambda: sample_layout(np.random.default_rng([0, 0])),
    "seed0_3": lambda: sample_layout(np.random.default_rng([0, 3])),
    # lost its certificate on the ice for 9 steps with cbf_condition 'continuous' (lane change certified,
    # the continuous-time condition let H fall below 0 over the held steps); 'sampled' keeps it
    "seed0_6": lambda: sample_layout(np.random.default_rng([0, 6])),
}


def _world(name):
    make = LAYOUTS[name]
    return HighwayWorld() if make is None else HighwayWorld(obstacles=make())


@pytest.fixture(scope="module")
def plcbf():
    return load_filter(CFG)


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_plcbf_with_mpcc_is_safe(plcbf, name):
    w = _world(name)
    ep = run_episode(w, MPCCPlanner(v_ref=10.0), plcbf, steps=STEPS)
    assert ep.failure is None, (ep.failure, len(ep.u))
    assert len(ep.u) == STEPS
    assert np.min(ep.clearance) >= 0.0
    assert ep.states[-1, 0] > 100.0                        # got past the obstacles
    assert all(w.failure(x) is None for x in ep.states)
    assert np.all(np.abs(ep.states[:, 1]) <= 5.05)
    lost, _ = count_fallbacks(ep.H, ep.status)
    assert lost == 0, f"{lost} steps without a certified policy"


@pytest.mark.parametrize("name", list(LAYOUTS))
def test_mpcc_alone_collides(name):
    w = _world(name)
    ep = run_episode(w, MPCCPlanner(v_ref=10.0), None, steps=STEPS)
    assert ep.failure == "collision", ep.failure
    assert np.min(ep.clearance) < 0.0


# -- (5) PCBF with the stop policy only -------------------------------------------------------------
def test_pcbf_stop_only_collides_on_ice():
    stop = [e for e in load_library_entries(REPO / "config" / "highway_library.yaml") if e["name"] == "stop"]
    assert len(stop) == 1
    filt = load_filter(CFG, overrides={"library": stop})
    assert filt.policy_names == ("stop",)
    ep = run_episode(HighwayWorld(), MPCCPlanner(v_ref=10.0), filt, steps=STEPS)
    assert ep.failure == "collision", (ep.failure, ep.summary())
