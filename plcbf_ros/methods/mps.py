"""Model Predictive Shielding (Bastani, ACC 2021) on the common step interface.

Each step, the candidate "hold the nominal command for one control period, then the backup policy for
the horizon" is rolled out (switching.candidate_values with s = 1). If its value is positive the
nominal command is applied; otherwise the backup's own input pi_b(x) is (the shield keeps executing
the backup for as long as the nominal's next state is not recoverable). The check is repeated every
step, so the method keeps no state between steps: it is a pure function of its inputs.

FilterInfo (one policy row, the backup): H is the value of the trajectory applied (the candidate when
the nominal is applied, the backup from x otherwise); status NO_SAFE_POLICY when that is <= 0 (the
certificate is lost: neither the candidate nor the backup from x stays safe over the horizon).
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from .base import FilterParams, FilterSpec, HostFilter, _pack
from .switching import candidate_values, prepare, single_fallback_info


def pure_step(spec: FilterSpec, params: FilterParams, x, snapshot, u_nom, plan, plan_len, path=None, path_len=None):
    """One MPS step: (u, FilterInfo)."""
    x, snap, env, ctx, u_clean, bad, x_ok, nom_ok = prepare(spec, params, x, snapshot, u_nom, plan, plan_len, path,
                                                            path_len)
    cand = candidate_values(spec, params, x, snap, env, ctx, jnp.array([0, 1]), 1)
    H_backup, H_nominal = cand.H[0], cand.H[1]
    u_backup = cand.u0[0, 0]
    use_nominal = nom_ok & (H_nominal > 0)
    u = jnp.where(use_nominal, ctx.u_nom, u_backup)
    H = jnp.where(use_nominal, H_nominal, H_backup)
    u_nom_eff = jnp.where(nom_ok, u_clean, u_backup)
    rollouts = jnp.where(use_nominal, cand.rollouts[1], cand.rollouts[0])[None, : spec.horizon_steps + 1]
    return single_fallback_info(params, u, H, u_backup, u_nom_eff, use_nominal, bad, x_ok, nom_ok, rollouts,
                                spec.model.n)


class MPSFilter(HostFilter):
    """MPS with the library's single ``backup_policy``; ``step(x, snapshot, u_nom[, plan, path])``."""

    method = "mps"

    def __init__(self, spec: FilterSpec, params: FilterParams):
        if len(spec.library) != 1:
            raise ValueError(f"backup_policy: mps takes one policy, got {len(spec.library)}")
        self._init_host(spec, params)
        self._pure = jax.jit(lambda *a: _pack(pure_step(spec, *a)))

    def reset(self) -> None:
        """MPS keeps no state between steps."""

    def step(self, x, snapshot, u_nom, plan=None, path=None):
        """Shield one nominal command. Returns (u (m,), FilterInfo of NumPy arrays)."""
        return self._call_packed(self._pure, lambda *a: pure_step(self.spec, *a),
                                 self._inputs(x, snapshot, u_nom, plan, path))
