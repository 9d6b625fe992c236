"""gatekeeper (Agrawal, Chen, Panagou, T-RO 2024) on the common step interface.

Every control step is an event. The candidates follow the nominal for a switching time of s steps
and the backup after (switching.candidate_values), s in {K D, (K - 1) D, ..., D} (D =
``switch_steps``, K = ``candidates``), searched downward: the first candidate whose value over its
nominal phase plus a full backup horizon is positive is committed and the nominal command applied.
If none is safe, the previous commitment is kept: its stored nominal-phase inputs are applied in
order while they last (``remaining`` > 0 steps), then the backup policy. The nominal phase of a new
candidate is predicted with the library's ``nominal_policy`` (the planner's model: the MPCC plan on
the highway, waypoint tracking on the quadrotor); the committed trajectory is replayed as it was
certified, not re-planned by the nominal (a re-planning nominal would leave the certified
trajectory: on the highway the MPCC steers back into its lane in the middle of a certified lane
change).

The commitment is explicit state, ``GatekeeperState(remaining, inputs)`` (steps of nominal phase
left and their inputs), an input and an output of the pure step, so replay and batching are
deterministic; GatekeeperFilter keeps it between calls for convenience (``state``, ``reset()``).

FilterInfo (one policy row, the backup): H is the value of the trajectory applied (the committed
candidate, or the previous commitment re-evaluated with today's snapshot); status NO_SAFE_POLICY
when that is <= 0.
"""
from __future__ import annotations

from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from .base import FilterInfo, FilterParams, FilterSpec, HostFilter, _pack
from .contract import BatchedStep, StepInputs
from .switching import candidate_values, prepare, single_fallback_info


class GatekeeperState(NamedTuple):
    """remaining: () int32, nominal-phase steps left in the committed trajectory (0: backup, or no
    commitment); inputs: (L, m) those steps' inputs, the next one first (L = switch_steps x candidates)."""

    remaining: jnp.ndarray
    inputs: jnp.ndarray


class Schedule(NamedTuple):
    """The searched switching times: candidates x switch_steps, (candidates - 1) x switch_steps, ...,
    switch_steps control steps (static: a change recompiles)."""

    switch_steps: int
    candidates: int

    @property
    def longest(self) -> int:
        """The longest nominal phase L = switch_steps x candidates (the length of a commitment)."""
        return self.switch_steps * self.candidates


def initial_state(steps: int, m: int) -> GatekeeperState:
    return GatekeeperState(np.zeros((), np.int32), np.zeros((steps, m)))


def _shift(seq, by: int = 1):
    """seq[by:] padded with its last row (the next commitment step first)."""
    return jnp.concatenate([seq[by:], jnp.repeat(seq[-1:], by, axis=0)])


def pure_step(spec: FilterSpec, params: FilterParams, schedule: Schedule, state: GatekeeperState,
              inp: StepInputs):
    """One gatekeeper step: (u, FilterInfo, new state)."""
    prep = prepare(spec, params, inp)
    nom_ok = prep.nom_ok
    switch_steps, candidates, max_s = schedule.switch_steps, schedule.candidates, schedule.longest
    remaining = jnp.clip(state.remaining, 0, max_s)
    stored = state.inputs
    search = switch_steps * jnp.arange(candidates, 0, -1)                 # K D, ..., D (downward)
    switch = jnp.concatenate([jnp.zeros(1, jnp.int32), remaining[None].astype(jnp.int32), search.astype(jnp.int32)])
    C = switch.shape[0]
    replay = jnp.arange(C) == 1                                           # row 1: the commitment, replayed
    seq = jnp.zeros((C,) + stored.shape, stored.dtype).at[1].set(stored)
    cand = candidate_values(spec, params, prep, switch, max_s, nominal_index=1, replay=replay, seq=seq)
    H_search = cand.H[2:]
    safe = (H_search > 0) & nom_ok
    found = jnp.any(safe)
    first = jnp.argmax(safe)                                              # the latest safe switching time
    keep = nom_ok & ~found & (remaining > 0)                              # the previous commitment, continued
    u_backup = cand.u0[0, 0]
    u = jnp.where(found, prep.ctx.u_nom, jnp.where(keep, stored[0], u_backup))
    row = jnp.where(found, 2 + first, 1)
    H = cand.H[row]
    new_remaining = jnp.where(found, search[first] - 1, jnp.where(keep, remaining - 1, 0))
    new_remaining = jnp.where(prep.bad | ~nom_ok, 0, new_remaining).astype(jnp.int32)
    new_inputs = jnp.where(found, _shift(cand.u0[2 + first]), _shift(stored))
    rollouts = cand.rollouts[row][None, : spec.horizon_steps + 1]
    u, info = single_fallback_info(params, prep, u, H, u_backup, found | keep, rollouts)
    return u, info, GatekeeperState(new_remaining, new_inputs)


class GatekeeperFilter(HostFilter):
    """gatekeeper with ``backup_policy`` and ``nominal_policy`` (library rows 0 and 1)."""

    method = "gatekeeper"

    def __init__(self, spec: FilterSpec, params: FilterParams, switch_steps: int = 5, candidates: int = 12):
        if len(spec.library) != 2:
            raise ValueError(f"nominal_policy: gatekeeper takes a backup and a nominal policy, got {len(spec.library)}")
        if switch_steps < 1:
            raise ValueError(f"gatekeeper_switch_steps: must be >= 1, got {switch_steps}")
        if candidates < 1:
            raise ValueError(f"gatekeeper_candidates: must be >= 1, got {candidates}")
        self._init_host(spec, params)
        self.policy_names = spec.library.names[:1]      # one FilterInfo row: the backup
        self.switch_steps, self.candidates = int(switch_steps), int(candidates)
        self.schedule = Schedule(self.switch_steps, self.candidates)
        self._fn = lambda st, p, *a: pure_step(spec, p, self.schedule, st, StepInputs(*a))
        self._pure = jax.jit(lambda st, *a: _pack(self._fn(st, *a)))
        self.state = initial_state(self.schedule.longest, spec.model.m)

    def reset(self) -> None:
        """Forget the commitment (start of an episode, or after the inputs went stale)."""
        self.state = initial_state(self.schedule.longest, self.spec.model.m)

    def batched_step(self) -> BatchedStep:
        """The pure step of one robot for methods/batch.py; every robot carries its own commitment."""
        spec, params, schedule, m = self.spec, self.params, self.schedule, self.spec.model.m

        def pure(state, inp):
            u, info, state = pure_step(spec, params, schedule, state, inp)
            return (u, info), state

        def init(batch):
            return GatekeeperState(jnp.zeros(batch, jnp.int32), jnp.zeros((batch, schedule.longest, m)))

        return BatchedStep(pure, init)

    def step_with_state(self, state: GatekeeperState, x, snapshot, u_nom, plan=None, path=None):
        """The pure step: (u, FilterInfo, new state); ``self.state`` is not touched."""
        args = (GatekeeperState(np.int32(state.remaining), np.asarray(state.inputs, np.float64)),) + \
            self._inputs(x, snapshot, u_nom, plan, path)
        leaves = self._call_packed(self._pure, self._fn, args, leaves=True)
        return leaves[0], FilterInfo(*leaves[1:-2]), GatekeeperState(np.int32(leaves[-2]), leaves[-1])

    def step(self, x, snapshot, u_nom, plan=None, path=None):
        """Filter one nominal command with the held commitment. Returns (u (m,), FilterInfo)."""
        u, info, self.state = self.step_with_state(self.state, x, snapshot, u_nom, plan, path)
        return u, info
