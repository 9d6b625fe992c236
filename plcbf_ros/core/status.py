"""Failure-reason codes shared by the core filter and the ROS node (failures are values)."""
from __future__ import annotations

import enum


class Status(enum.IntEnum):
    """Why a command is what it is. 0 is nominal operation; higher is more severe."""

    OK = 0
    NO_SAFE_POLICY = 1        # no policy certified (H_T <= 0 for all); largest H_T used
    QP_INFEASIBLE = 2         # selected policy's own control applied
    NONFINITE_NOMINAL = 3     # nominal command had NaN/Inf; selected policy's control used as nominal
    NONFINITE_STATE = 4       # state had NaN/Inf: fallback command
    NONFINITE_SNAPSHOT = 5    # obstacles/friction had NaN/Inf: fallback command
    WAITING_FOR_NOMINAL = 9   # no nominal command received yet (status timer only; nothing published)
    STALE_STATE = 10
    STALE_OBSTACLES = 11
    STALE_FRICTION = 12
    STALE_NOMINAL = 13
    NO_STATE = 14
    CLOCK_JUMP = 15           # node time jumped (sim time looped or skipped): timed inputs dropped
    BAD_NAMES = 20
    BAD_SIZE = 21
    BAD_CLOUD = 22
    IMPLAUSIBLE_STATE = 23    # finite but outside the configured physical bounds (runtime.Plausibility)
    IMPLAUSIBLE_FRICTION = 24
    INTERNAL_ERROR = 30

    @property
    def reason(self) -> str:
        return _REASONS[self]

    @property
    def is_fallback(self) -> bool:
        """True when the published command is not the QP solution for good data."""
        return self != Status.OK


_REASONS = {
    Status.OK: "ok",
    Status.NO_SAFE_POLICY: "fallback: no safe policy",
    Status.QP_INFEASIBLE: "fallback: QP infeasible",
    Status.NONFINITE_NOMINAL: "non-finite nominal",
    Status.NONFINITE_STATE: "non-finite state",
    Status.NONFINITE_SNAPSHOT: "non-finite obstacles or friction",
    Status.WAITING_FOR_NOMINAL: "waiting for nominal",
    Status.STALE_STATE: "stale state",
    Status.STALE_OBSTACLES: "stale obstacles",
    Status.STALE_FRICTION: "stale friction",
    Status.STALE_NOMINAL: "stale nominal",
    Status.NO_STATE: "no state received",
    Status.CLOCK_JUMP: "clock jump",
    Status.BAD_NAMES: "bad names",
    Status.BAD_SIZE: "bad size",
    Status.BAD_CLOUD: "bad obstacle cloud",
    Status.IMPLAUSIBLE_STATE: "implausible state",
    Status.IMPLAUSIBLE_FRICTION: "implausible friction",
    Status.INTERNAL_ERROR: "internal error",
}
