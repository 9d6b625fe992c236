"""v_ref^max by the paper's definition (Table I): the largest target speed that passes every benchmark
configuration in an offline worst-case-clearance analysis at the friction transition.

Offline means no closed loop: the car is assumed to cruise in its start lane (centre, y = 0, heading
0) at v_ref until it reaches the black-ice boundary (the friction transition, where the estimate
switches to mu = 0.25). From that state each fallback maneuver is rolled out with mu = 0.25 and every
obstacle of the layout known, over a long horizon (``horizon`` s, long enough for braking to rest or
for a lane change to pass the obstacles), through the filter's own rollout (the same policies,
integrator and constraint function: obstacles with the vehicle's true 1.5 m radius, road edges,
yaw-rate and sideslip bounds). Its worst-case clearance is H = min over the rollout of h. A
single-fallback method passes a layout when its fallback's H > 0; PL-CBF when some policy of its
library has H > 0 (its certificate is the best policy's). v_ref^max is the largest speed on the
0.25 m/s grid up to 10 m/s such that every grid speed up to it passes all layouts.

The analysis depends only on the fallback maneuvers, so MPS, gatekeeper, Backup CBF and PCBF with the
same fallback get the same figure (the paper's differ by 0.25 m/s between methods with pi_stop).
"""
from __future__ import annotations

import math

import numpy as np

GRID = tuple(0.25 * k for k in range(1, 41))


def transition_state(v_ref: float, ice_center=(70.0, 0.0), ice_radius: float = 15.0, lane_y: float = 0.0):
    """The car at the ice boundary in its lane, cruising at v_ref (8 vehicle states)."""
    x_ice = ice_center[0] - math.sqrt(max(ice_radius ** 2 - (lane_y - ice_center[1]) ** 2, 0.0))
    return np.array([x_ice, lane_y, 0.0, 0.0, 0.0, v_ref, 0.0, 0.0])


def policy_clearances(config_dir, layouts, grid=GRID, horizon: float = 8.0, mu: float = 0.25,
                      robot_radius: float = 1.5) -> tuple:
    """(policy names, H (len(grid), len(layouts), P)): each library policy's worst-case clearance."""
    from ...config import load_filter
    from ...core.snapshot import make_snapshot
    from ...scenarios.highway import HighwayWorld
    from .trial import set_v_ref

    filt = load_filter(config_dir / "highway.yaml", overrides={"horizon": float(horizon),
                                                               "robot_radius": float(robot_radius)})
    world = HighwayWorld()
    H = np.zeros((len(grid), len(layouts), len(filt.policy_names)))
    for i, v in enumerate(grid):
        set_v_ref(filt, v)
        x = transition_state(v, world.ice_center, world.ice_radius)
        for j, layout in enumerate(layouts):
            snap = make_snapshot(layout, mu, filt.spec.max_obstacles, reference_position=x[:2])
            _, info = filt.step(x, snap, np.zeros(filt.m))
            H[i, j] = info.H
    return filt.policy_names, H


def vref_max(passes: np.ndarray, grid=GRID):
    """Largest grid speed with every speed up to it passing (passes: (len(grid),) bools); None if none."""
    best = None
    for v, ok in zip(grid, passes):
        if not ok:
            break
        best = v
    return best


def offline_table(rows, config_dir, layouts, **kw) -> dict:
    """{'Method:fallback': v_ref^max} for the Table I rows (fallback = a policy name or 'library')."""
    names, H = policy_clearances(config_dir, layouts, **kw)
    out = {}
    for method, fallback in rows:
        cols = list(range(len(names))) if fallback == "library" else [names.index(fallback)]
        ok = np.all(np.max(H[:, :, cols], axis=2) > 0.0, axis=1)         # every layout, per speed
        out[f"{method}:{fallback}"] = vref_max(ok)
    return out
