"""Method names of the evaluation tables <-> the ``method`` keys of plcbf_ros.methods.

Rows of the tables are ``Display:fallback`` (``MPS:stop``, ``PL-CBF:library``, ``PL-CBF:P=64``);
``--methods`` takes display names or method keys, with or without ``:fallback`` (``mps``,
``gatekeeper:left``, ``PCBF:stop``, ``pl_cbf``).
"""
from __future__ import annotations

from . import UsageError

DISPLAY = {"pl_cbf": "PL-CBF", "pcbf": "PCBF", "mps": "MPS", "gatekeeper": "gatekeeper",
           "backup_cbf": "Backup CBF", "mi_mpc": "MI-MPC"}
KEY = {v: k for k, v in DISPLAY.items()}


def method_key(display: str) -> str:
    """'Backup CBF' -> 'backup_cbf' (variants such as 'PL-CBF+stop' map to their base method)."""
    return KEY.get(display.split("+")[0], display)


def select(rows, wanted) -> list:
    """The (display, fallback) rows matching ``wanted`` (None: all). Raises UsageError naming an
    entry that matches nothing."""
    if wanted is None:
        return list(rows)
    out = []
    for w in wanted:
        name, _, fb = w.partition(":")
        key = KEY.get(name, name.lower().replace("-", "_").replace(" ", "_"))
        hit = [r for r in rows if method_key(r[0]) == key or r[0] == name]
        hit = [r for r in hit if not fb or r[1] == fb]
        if not hit:
            raise UsageError(f"--methods: '{w}' matches no row (rows: {[f'{a}:{b}' for a, b in rows]})")
        out += [r for r in hit if r not in out]
    return [r for r in rows if r in out]


def overrides(display: str, fallback: str, nominal: str = "nominal") -> dict:
    """load_filter overrides of a single-fallback row (the backup picked by name)."""
    key = method_key(display)
    ov = {"method": key}
    if key in ("pcbf", "mps", "gatekeeper", "backup_cbf"):
        ov["backup_policy"] = fallback
    if key == "gatekeeper":
        ov["nominal_policy"] = nominal
    return ov
