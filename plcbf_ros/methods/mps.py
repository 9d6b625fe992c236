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
from .contract import BatchedStep, StepInputs
from .switching import candidate_values, prepare, single_fallback_info


def pure_step(spec: FilterSpec, params: FilterParams, inp: StepInputs):
    """One MPS step: (u, FilterInfo)."""
    prep = prepare(spec, params, inp)
    cand = candidate_values(spec, params, prep, jnp.array([0, 1]), 1)
    H_backup, H_nominal = cand.H[0], cand.H[1]
    u_backup = cand.u0[0, 0]
    use_nominal = prep.nom_ok & (H_nominal > 0)
    u = jnp.where(use_nominal, prep.ctx.u_nom, u_backup)
    H = jnp.where(use_nominal, H_nominal, H_backup)
    rollouts = jnp.where(use_nominal, cand.rollouts[1], cand.rollouts[0])[None, : spec.horizon_steps + 1]
    return single_fallback_info(params, prep, u, H, u_backup, use_nominal, rollouts)


class MPSFilter(HostFilter):
    """MPS with the library's single ``backup_policy``; ``step(x, snapshot, u_nom[, plan, path])``."""

    method = "mps"

    def __init__(self, spec: FilterSpec, params: FilterParams):
        if len(spec.library) != 1:
            raise ValueError(f"backup_policy: mps takes one policy, got {len(spec.library)}")
        self._init_host(spec, params)
        self._fn = lambda p, *a: pure_step(spec, p, StepInputs(*a))
        self._pure = jax.jit(lambda *a: _pack(self._fn(*a)))

    def reset(self) -> None:
        """MPS keeps no state between steps."""

    def batched_step(self) -> BatchedStep:
        """The pure step of one robot for methods/batch.py."""
        spec, params = self.spec, self.params
        return BatchedStep(lambda state, inp: (pure_step(spec, params, inp), state))

    def step(self, x, snapshot, u_nom, plan=None, path=None):
        """Shield one nominal command. Returns (u (m,), FilterInfo of NumPy arrays)."""
        return self._call_packed(self._pure, self._fn, self._inputs(x, snapshot, u_nom, plan, path))
