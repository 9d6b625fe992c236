"""ROS-free scenario worlds (obstacles, sensing, nominal planners, metrics); nodes only wrap them.

``SCENARIOS`` maps a scenario name to its world class, nominal planner class and default
filter configuration file (under config/).
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Scenario:
    """world(seed) builds the world (seed picks a random layout where the scenario has one);
    planner(world) builds the nominal planner for it."""

    name: str
    world: object
    planner: object
    filter_config: str


def _highway_world(seed=None):
    import numpy as np

    from .highway import HighwayWorld, sample_layout

    if seed is None or seed < 0:
        return HighwayWorld()
    return HighwayWorld(obstacles=sample_layout(np.random.default_rng([int(seed), 0])))


def _highway_planner(world):
    from .mpcc import MPCCPlanner

    return MPCCPlanner(v_ref=world.v0)


def _quadrotor_world(seed=None):
    import numpy as np

    from .quadrotor import WarehouseWorld

    if seed is None or seed < 0:
        seed = 0                                  # the default layout: trial 0 of seed 0
    return WarehouseWorld.sampled(np.random.default_rng([int(seed), 0]))


def _quadrotor_planner(world):
    from .quadrotor import WaypointPlanner

    return WaypointPlanner(waypoints=world.waypoints)


def _registry():
    from .double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

    return {
        "double_integrator": Scenario("double_integrator", lambda seed=None: DoubleIntegratorWorld(),
                                      lambda world: GoToGoalPlanner(goal=world.goal, a_max=world.a_max),
                                      "double_integrator.yaml"),
        "highway": Scenario("highway", _highway_world, _highway_planner, "highway.yaml"),
        "quadrotor": Scenario("quadrotor", _quadrotor_world, _quadrotor_planner, "quadrotor.yaml"),
    }


def get_scenario(name: str) -> Scenario:
    reg = _registry()
    if name not in reg:
        raise ValueError(f"scenario: unknown '{name}' (known: {sorted(reg)})")
    return reg[name]


def scenario_names():
    return sorted(_registry())
