"""Fallback policies per model; importing this package registers every policy type.

  double_integrator.py  stop, go_to_goal, brake_and_swerve (paper Sec. VI-A)
  vehicle.py            lane keeping and lane changes of the highway car (Sec. VI-B)
  quadrotor.py          evasive headings, stop, waypoint nominal and retrace (Sec. VI-C)
  unicycle.py           stop and arc of a Twist-commanded mobile base

The registry itself (``register_policy``, ``build_library``, the generic ``nominal`` and
``constant_input`` types) is core/registry.py; a policy is a pure function ``pi(x, k, params, ctx)``.
Build libraries through this package (or plcbf_ros.config) so that every type is registered.
"""
from __future__ import annotations

from ..core.registry import Library, PolicyContext, PolicyGroup, build_library, register_policy, resolve_policy_type
from . import double_integrator, quadrotor, unicycle, vehicle  # noqa: F401  (registration)

__all__ = ["Library", "PolicyContext", "PolicyGroup", "build_library", "register_policy", "resolve_policy_type"]
