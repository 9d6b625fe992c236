"""What the scenario experiments share: per-trial accounting of a closed loop."""
from __future__ import annotations

import numpy as np


def count_fallbacks(H, status) -> tuple:
    """(steps with no certified policy, steps where a certified policy existed but the QP was
    infeasible) from per-step H_T (T, P) and status codes (T,)."""
    from ..core.status import Status

    H = np.asarray(H, float).reshape(len(status), -1) if len(status) else np.zeros((0, 1))
    lost = ~np.any(H > 0.0, axis=1)
    qp_fb = (np.asarray(status) == int(Status.QP_INFEASIBLE)) & ~lost
    return int(lost.sum()), int(qp_fb.sum())
