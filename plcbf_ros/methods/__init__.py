"""Safety-filter methods, one file each, all with the same step interface (base.py).

  pl_cbf.py      PL-CBF (paper Alg. 1): a library of fallbacks, volume selection, one CBF-QP;
                 ``pcbf`` is the same machinery with the single ``backup_policy`` (Sec. II-B)
  mps.py         Model Predictive Shielding (Bastani 2021): nominal step + backup rollout, else backup
  gatekeeper.py  gatekeeper (Agrawal, Chen, Panagou 2024): nominal-then-backup candidates, switching time
                 searched downward, the first safe one committed
  backup_cbf.py  Backup CBF (Chen, Jankovic, Santillo, Ames 2021): a CBF constraint at every sample of the
                 backup flow (sensitivities by autodiff) plus a terminal-set constraint, one QP
  mi_mpc.py      mixed-integer MPC (Borrelli, Bemporad, Morari): binaries choose exactly one maneuver
                 rollout of the library (big-M), solved by a MIP solver

Every method is built by ``build(method, spec, params, options)`` from a validated configuration
(plcbf_ros/config.py): ``options`` holds the method's own keys of METHOD_OPTIONS, short names without the
method prefix. A method object has ``step(x, snapshot, u_nom, plan=None, path=None) -> (u, FilterInfo)``,
``reset()``, ``policy_names``, ``spec``, ``params``; methods that keep state between steps also have
``state`` and the pure ``step_with_state(state, x, snapshot, u_nom, plan, path) -> (u, info, state)``.
"""
from __future__ import annotations

import importlib

# method name -> (module, class)
METHODS = {
    "pl_cbf": ("pl_cbf", "SafetyFilter"),
    "pcbf": ("pl_cbf", "SafetyFilter"),
    "mps": ("mps", "MPSFilter"),
    "gatekeeper": ("gatekeeper", "GatekeeperFilter"),
    "backup_cbf": ("backup_cbf", "BackupCBFFilter"),
    "mi_mpc": ("mi_mpc", "MIMPCFilter"),
}

# Which library policies a method uses: 'library' (all), 'backup' ([backup_policy]) or
# 'backup+nominal' ([backup_policy, nominal_policy], in that order).
POLICY_USE = {"pl_cbf": "library", "pcbf": "backup", "mps": "backup", "gatekeeper": "backup+nominal",
              "backup_cbf": "backup", "mi_mpc": "library"}

# Method-specific parameters: key -> (type, default, help); plcbf_ros/parameters.py makes each an entry of the
# parameter table (bounds there). Keys of another method are start-up errors unless at their default.
METHOD_OPTIONS = {
    "pl_cbf": {},
    "pcbf": {},
    "mps": {},
    "gatekeeper": {
        "gatekeeper_switch_steps": (int, 5, "spacing of the candidate switching times [control steps]"),
        "gatekeeper_candidates": (int, 12, "number of switching times searched (the longest nominal phase is "
                                           "candidates x switch_steps steps)"),
    },
    "backup_cbf": {
        "backup_cbf_terminal_speed": (float, -1.0, "terminal set {|v| <= this} at the rollout's end (speed of the "
                                                   "model's velocity states); < 0: no terminal-set constraint"),
        "backup_cbf_stride": (int, 1, "every stride-th rollout sample gets a CBF constraint (1: all)"),
    },
    "mi_mpc": {
        "mi_mpc_stride": (int, 4, "every stride-th rollout sample of each maneuver is constrained"),
        "mi_mpc_time_limit": (float, 2.0, "MIP solver time limit per step [s]"),
    },
}


def method_class(method: str):
    if method not in METHODS:
        raise ValueError(f"method: unknown '{method}' (known: {sorted(METHODS)})")
    module, cls = METHODS[method]
    return getattr(importlib.import_module(f"{__name__}.{module}"), cls)


def build(method: str, spec, params, options: dict):
    """The method object for a validated spec and params (options: the method's keys, prefix removed)."""
    cls = method_class(method)
    if method in ("pl_cbf", "pcbf"):
        filt = cls(spec, params)
        filt.method = method
        return filt
    return cls(spec, params, **options)


def short_name(method: str, key: str) -> str:
    prefix = method + "_"
    return key[len(prefix):] if key.startswith(prefix) else key
