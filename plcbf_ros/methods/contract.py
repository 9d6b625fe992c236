"""The pure-step contract: one robot's padded inputs (StepInputs) and the hook batch.py vmaps (BatchedStep).

The switching methods' pure steps (mps, gatekeeper) and the analyses of Backup CBF and MI-MPC take their
per-step inputs as one StepInputs. A method whose step can be vmapped over robots exposes
``batched_step() -> BatchedStep`` (PL-CBF, PCBF, MPS, gatekeeper, Backup CBF; not MI-MPC, whose MIP is
solved on the host one state at a time). batch.py vmaps ``pure`` over B robots and, for methods with a
host part (Backup CBF's QP), hands the stacked outputs to ``finish``; it never needs to know which
method it runs.
"""
from __future__ import annotations

from typing import Any, Callable, NamedTuple, Optional


class StepInputs(NamedTuple):
    """One robot's inputs of a pure step, padded as ``HostFilter._inputs`` pads them.

    x (n,); snapshot: a Snapshot; u_nom (m,); plan (max_plan, m) with plan_len (< 0: no plan, row 0 = u_nom);
    path (max_path, d) with path_len (0: no path).
    """

    x: Any
    snapshot: Any
    u_nom: Any
    plan: Any
    plan_len: Any
    path: Any
    path_len: Any


def no_state(batch: int) -> None:
    """The method state of a stateless method (any batch size)."""
    return None


class BatchedStep(NamedTuple):
    """What batch.py vmaps.

    pure(state, StepInputs) -> (out, state): traceable for one robot, the method's params bound (those of
    the moment ``batched_step()`` was called). Without ``finish``, out is (u (m,), FilterInfo); with it, out
    is anything and ``finish(out)`` (out's leaves stacked over B robots, NumPy) returns
    (U (B, m), H (B, P), status (B,)) on the host.
    init(B): the method state of B robots (leading axis B; None for stateless methods).
    """

    pure: Callable
    init: Callable[[int], Any] = no_state
    finish: Optional[Callable] = None
