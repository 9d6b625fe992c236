"""ROS-free scenario worlds (obstacles, sensing, nominal planners, metrics); nodes only wrap them.

``SCENARIOS`` maps a scenario name to its world class, nominal planner class and default
filter configuration file (under config/).
"""
from __future__ import annotations

import dataclasses


@dataclasses.dataclass(frozen=True)
class Scenario:
    name: str
    world: type
    planner: type
    filter_config: str


def _registry():
    from .double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

    return {"double_integrator": Scenario("double_integrator", DoubleIntegratorWorld, GoToGoalPlanner,
                                          "double_integrator.yaml")}


def get_scenario(name: str) -> Scenario:
    reg = _registry()
    if name not in reg:
        raise ValueError(f"scenario: unknown '{name}' (known: {sorted(reg)})")
    return reg[name]


def scenario_names():
    return sorted(_registry())
