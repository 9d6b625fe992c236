"""ROS-free PL-CBF core: models, constraints, policies, rollouts, volume, QP, filters, config."""
from .config import ConfigError, build_filter, load_filter
from .filters import FilterInfo, FilterParams, FilterSpec, SafetyFilter, make_params
from .models import ControlAffineModel, Env, double_integrator, make_model
from .policies import Library, PolicyContext, build_library, register_policy
from .snapshot import Snapshot, make_snapshot
from .status import Status

__all__ = [
    "ConfigError", "build_filter", "load_filter", "FilterInfo", "FilterParams", "FilterSpec", "SafetyFilter",
    "make_params", "ControlAffineModel", "Env", "double_integrator", "make_model", "Library", "PolicyContext",
    "build_library", "register_policy", "Snapshot", "make_snapshot", "Status",
]
