"""What the safety-filter methods share (ROS-free): constraints, policies, rollouts, volume, QP, config."""
from .config import ConfigError, build_filter, load_filter
from ..methods.base import FilterInfo, FilterParams, FilterSpec, make_params
from ..methods.pl_cbf import SafetyFilter
from ..models import ControlAffineModel, Env, make_model
from ..models.double_integrator import double_integrator
from .policies import Library, PolicyContext, build_library, register_policy
from .snapshot import Snapshot, make_snapshot
from .status import Status

__all__ = [
    "ConfigError", "build_filter", "load_filter", "FilterInfo", "FilterParams", "FilterSpec", "SafetyFilter",
    "make_params", "ControlAffineModel", "Env", "double_integrator", "make_model", "Library", "PolicyContext",
    "build_library", "register_policy", "Snapshot", "make_snapshot", "Status",
]
