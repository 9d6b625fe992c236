"""Models, one file each: a model is data plus pure functions (base.ControlAffineModel).

  double_integrator.py  planar double integrator (paper eq. 21)
  vehicle.py            8-state Fiala-tire vehicle (eqs. 22-25)
  quadrotor.py          linear 12-state quadrotor (Sec. VI-C)
  unicycle.py           kinematic unicycle of a Twist-commanded mobile base

Dynamics only; each model's fallback policies are in plcbf_ros.policies.
"""
from __future__ import annotations

from .base import ControlAffineModel, Env, default_env, zoh_matrices


def _vehicle(**params):
    from .vehicle import vehicle

    return vehicle(**params)


def _quadrotor(**params):
    from .quadrotor import quadrotor

    return quadrotor(**params)


def _double_integrator(**params):
    from .double_integrator import double_integrator

    return double_integrator(**params)


def _unicycle(**params):
    from .unicycle import unicycle

    return unicycle(**params)


MODELS: dict = {"double_integrator": _double_integrator, "vehicle": _vehicle, "quadrotor": _quadrotor,
                "unicycle": _unicycle}


def make_model(name: str, **params) -> ControlAffineModel:
    """Build a registered model by name; unknown names raise a ValueError naming the key."""
    if name not in MODELS:
        raise ValueError(f"model: unknown model '{name}' (known: {sorted(MODELS)})")
    try:
        model = MODELS[name](**params)
    except TypeError as exc:
        raise ValueError(f"model.{name}: bad parameters {sorted(params)}: {exc}") from None
    model.check()
    return model


__all__ = ["ControlAffineModel", "Env", "default_env", "zoh_matrices", "make_model", "MODELS"]
