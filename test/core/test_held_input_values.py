"""rollout.held_input_next_values (verify_step's candidates: h evaluated after the scan) against the
in-scan H_next of batched_values with fixed rows, for stateful policies whose memory depends on the
rollout (retrace steps back through the waypoints) and with the sensing frontier on; the memory is per
candidate row. The verify rule itself is checked against NumPy in test_speed_paths.py."""
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np

from plcbf_ros.config import load_filter
from plcbf_ros.core.registry import PolicyContext
from plcbf_ros.core.rollout import batched_values, held_input_next_values
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.models.base import Env
from plcbf_ros.precision import enable_x64

enable_x64()
CFG = Path(__file__).resolve().parents[2] / "test" / "data" / "quadrotor_reference_setup.yaml"   # one 2.3 m inflation
PATH = np.array([(10, 10), (30, 10), (30, 30), (31.5, 31.0)], float)
OBSTACLES = np.array([[40.0, 40.0, 0, 0, 0, 0, 7.0], [24.0, 26.0, 0, -1.5, 0.5, 0, 2.4],
                      [36.0, 25.0, 0, -2.0, 0.0, 0, 2.4]])


def test_matches_the_in_scan_values_for_stateful_policies_with_the_frontier():
    lib = [{"name": "retrace", "type": "retrace", "params": {"speed": 2.8, "kp_v": 1.5, "threshold": 1.0}},
           {"name": "swerve", "type": "maneuver", "count": 3, "params": {"speed": 3.0, "switch_step": 20}},
           {"name": "back", "type": "maneuver", "params": {"speed": 3.0, "reverse": 1}}]
    filt = load_filter(CFG, overrides={"library": lib, "library_file": None, "sensing_range": 13.0,
                                       "unseen_obstacle_speed": 4.5, "unseen_obstacle_window": 1.0,
                                       "max_path": 4})
    spec, params = filt.spec, filt.params
    groups = spec.library.groups
    ctx = PolicyContext(params.u_min, params.u_max, jnp.zeros(4), jnp.zeros((1, 4)), jnp.asarray(1),
                        jnp.asarray(False), 1.0, jnp.asarray(PATH), jnp.asarray(len(PATH)))
    snap = make_snapshot(OBSTACLES, 1.0, spec.max_obstacles)
    # near the target (31.5, 31): retrace reaches it within the horizon and steps back to (30, 30), (30, 10)
    x0 = jnp.asarray(np.r_[31.0, 30.2, 0.0, 1.2, 0.6, 0.0, 0.02, 0.03, 0.0, 0.1, 0.0, 0.0])
    U = jnp.asarray([[0.0, 0.0, 0.0, 0.0], [6.0, -3.0, 2.0, 1.0], [-10.0, 10.0, -10.0, 10.0], [10.0, 10.0, 10.0, 10.0]])
    args = (spec.model, groups, params.policy_params)

    @jax.jit
    def both(x0, U):
        fast = held_input_next_values(*args, x0, U, Env(mu=1.0), ctx, snap, params.constraints, spec.dt,
                                      spec.horizon_steps, spec.integrator)
        Z = jnp.concatenate([jnp.broadcast_to(x0, (U.shape[0], 12)), jnp.zeros((U.shape[0], 1))], axis=1)
        (_, ref), (xs, _) = batched_values(*args, Z, Env(mu=1.0), ctx, snap, params.constraints, spec.dt,
                                           spec.horizon_steps, spec.integrator, V=U,
                                           fixed_rows=jnp.ones(U.shape[0], bool))
        return fast, ref
    fast, ref = both(x0, U)
    assert fast.shape == (len(spec.library), U.shape[0])
    np.testing.assert_allclose(np.asarray(fast), np.asarray(ref), rtol=0, atol=1e-12)
    # the candidates give different values (each row carries its own rollout and memory)
    assert np.ptp(np.asarray(ref), axis=1).max() > 0.01
