"""Physical plausibility of finite inputs (runtime.Plausibility, issue 15): outside the bounds an input is
rejected with a reason naming the field and the fallback is published; the defaults accept every
input the shipped scenarios produce."""
import numpy as np
import pytest

from plcbf_ros.core.snapshot import OBSTACLE_FIELDS, make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.runtime import FilterRuntime, Plausibility

X = np.array([-5.0, 0.2, 1.5, 0.0])
U_NOM = np.array([0.5, 0.0])
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])


def _rt(filt, **bounds):
    rt = FilterRuntime(filt, {"state": 0.5, "nominal": 0.5}, plausibility=Plausibility(**bounds))
    rt.on_state(X, 1.0)
    rt.on_obstacles(OBSTACLE, 1.0)
    return rt


@pytest.mark.parametrize("row,needle", [
    ([0, 0, 0, 0, 0, 0, -1.0], "radius -1 of obstacle 1 is not > 0"),
    ([0, 0, 0, 0, 0, 0, 0.0], "radius 0 of obstacle 1 is not > 0"),
    ([0, 0, 0, 0, 0, 0, 500.0], "radius 500 of obstacle 1 is above obstacle_radius_max 100"),
    ([0, 0, 0, 300.0, 0, 0, 1.0], "speed 300 of obstacle 1 is above obstacle_speed_max 200"),
    ([1e300, 0, 0, 0, 0, 0, 1.0], "position of obstacle 1 is beyond"),
])
def test_implausible_obstacles_give_the_fallback_naming_the_field(di_shipped, row, needle):
    rt = _rt(di_shipped)
    rt.on_obstacles(np.array([OBSTACLE[0], row]), 1.2)
    d = rt.on_nominal(U_NOM, 1.2)
    assert d.status == Status.BAD_CLOUD and d.fallback and needle in d.detail
    assert np.all(np.isfinite(d.u))
    rt.on_obstacles(OBSTACLE, 1.3)                          # good data restores normal operation
    assert rt.on_nominal(U_NOM, 1.3).status == Status.OK


@pytest.mark.parametrize("value", [np.nan, np.inf, -np.inf])
@pytest.mark.parametrize("field", OBSTACLE_FIELDS)
def test_nonfinite_obstacle_fields_are_rejected_not_dropped(di_shipped, field, value):
    """A NaN/Inf in any field of one obstacle row rejects the whole message (dropping the row would
    filter as if that obstacle were absent): NONFINITE_SNAPSHOT naming the field and the row, and the
    safest policy's control on the last good obstacles (the core step on them is the reference)."""
    rt = _rt(di_shipped)
    row = np.array([3.0, 1.0, 0.0, -0.5, 0.0, 0.0, 0.8])
    row[OBSTACLE_FIELDS.index(field)] = value
    rt.on_obstacles(np.array([OBSTACLE[0], row]), 1.2)
    d = rt.on_nominal(U_NOM, 1.2)
    assert d.status == Status.NONFINITE_SNAPSHOT and d.fallback
    assert f"{field} of obstacle 1 is {value}" in d.detail
    _, info = di_shipped.step(X, make_snapshot(OBSTACLE, 1.0, di_shipped.spec.max_obstacles), np.zeros(2))
    np.testing.assert_array_equal(d.u, np.asarray(info.u_policy)[int(np.argmax(info.H))])
    assert np.all(np.isfinite(d.u))
    rt.on_obstacles(OBSTACLE, 1.3)                          # good data restores normal operation
    assert rt.on_nominal(U_NOM, 1.3).status == Status.OK


def test_plausibility_rejects_a_nan_radius():
    """``r <= 0`` is False for NaN: the radius check must reject it by itself (Plausibility is public)."""
    why = Plausibility().obstacle_problem(np.array([OBSTACLE[0], [0, 0, 0, 0, 0, 0, np.nan]]))
    assert why == "radius nan of obstacle 1 is not > 0"


@pytest.mark.parametrize("x,needle", [
    ([1e300, 0.2, 1.5, 0.0], "px = 1e+300 m is beyond +-10000 m (position_max)"),
    ([-5.0, -2e4, 1.5, 0.0], "py = -20000 m is beyond"),
    ([-5.0, 0.2, 300.0, 0.0], "speed 300 is above speed_max 200"),
])
def test_implausible_states_give_the_fallback_naming_the_field(di_shipped, x, needle):
    rt = _rt(di_shipped)
    rt.on_state(np.array(x), 1.2)
    d = rt.on_nominal(U_NOM, 1.2)
    assert d.status == Status.IMPLAUSIBLE_STATE and needle in d.detail and d.fallback
    assert np.all(np.isfinite(d.u))


def test_friction_outside_its_range_is_rejected(di_shipped):
    rt = _rt(di_shipped)
    rt.on_friction(50.0, 1.2)
    d = rt.on_nominal(U_NOM, 1.2)
    assert d.status == Status.IMPLAUSIBLE_FRICTION and "friction 50 is outside [friction_min, friction_max]" in d.detail
    rt.on_friction(0.3, 1.3)
    assert rt.on_nominal(U_NOM, 1.3).status == Status.OK


def test_bounds_are_configurable_and_zero_disables(di_shipped):
    assert _rt(di_shipped, position_max=3.0).on_nominal(U_NOM, 1.0).status == Status.IMPLAUSIBLE_STATE
    rt = _rt(di_shipped, position_max=0.0)
    rt.on_state(np.array([1e300, 0.2, 1.5, 0.0]), 2.0)
    assert rt.inputs["state"].fault is None
    with pytest.raises(ValueError, match="speed_max: must be a number >= 0"):
        Plausibility(speed_max=-1.0)
    with pytest.raises(ValueError, match="friction_min: must be <= friction_max"):
        Plausibility(friction_min=2.0, friction_max=1.0)


@pytest.mark.parametrize("name", ["double_integrator", "highway", "quadrotor"])
def test_defaults_accept_the_shipped_scenarios(name):
    from plcbf_ros.config import load_filter, resolve_path
    from plcbf_ros.scenarios import get_scenario

    sc = get_scenario(name)
    world = sc.world(3)
    model = load_filter(resolve_path(sc.filter_config, key="config")).spec.model
    planner = sc.planner(world)
    p = Plausibility()
    x = np.array(world.x0, float)
    for k in range(120):                      # the scenario's own nominal closed loop (no filter): its data
        t = k * world.dt
        assert p.state_problem(x, model.state_names, model.position_indices, model.velocity_indices) is None
        assert p.obstacle_problem(world.visible_obstacles(x, t)) is None
        assert p.friction_problem(world.friction(x)) is None
        x = world.step(x, planner.command(x, t, world.friction(x)))
