"""What every safety-filter method shares: the static spec, the traced parameters, the diagnostics
record and the host-side wrapper (NumPy in, NumPy out, one jitted call per step).

Every method (pl_cbf, mps, gatekeeper, backup_cbf, mi_mpc) is a pure step
    step(params, [method_state,] x, snapshot, u_nom, plan, plan_len, path, path_len) -> (u, FilterInfo[, state])
with the same fault rules: a non-finite state or snapshot gives ``fallback_u``, a non-finite nominal is
replaced by the backup's own input, and the command is always finite and inside the input box.
"""
from __future__ import annotations

import dataclasses
import threading
import time
from typing import NamedTuple

import jax
import jax.numpy as jnp
import numpy as np

from ..core.constraints import ConstraintParams, make_constraint_params
from ..core.registry import Library, PolicyContext
from ..core.rollout import INTEGRATORS
from ..core.snapshot import Snapshot, make_snapshot
from ..models.base import ControlAffineModel, Env

QP_BACKENDS = ("closed_form", "osqp", "qpsolvers")
# 'lie': only L_g H and L_f H + dH/dt (m + 1 forward tangents; the default, grad_H is NaN in FilterInfo);
# 'forward' / 'reverse': the full gradient (n + 1 tangents, or a backward pass), reported in FilterInfo.grad_H.
GRADIENT_MODES = ("lie", "forward", "reverse")
# 'zoh': policies sampled once per rollout step and held over dt (the sampled closed loop, default);
# 'continuous': evaluated at every integrator stage.
POLICY_HOLDS = ("zoh", "continuous")
# 'continuous': eq. 11 with the Lie derivatives at x (first order in the control period dt);
# 'sampled': eq. 11 over one held control period, L_f H ~ (H_next(pi(x)) - H - dH_next pi(x)) / dt and
# L_g H ~ dH_next / dt from a rollout whose first input is held over dt (rollout.py,
# library_values_and_step_derivatives): a . u >= b then reads H_next(u) - eps >= (1 - alpha dt)(H - eps),
# the discrete-time CBF condition, exact up to the linearisation in the held input. Needs alpha dt <= 1.
CBF_CONDITIONS = ("continuous", "sampled")
# How the sampled condition's m input tangents are carried: 'rows' (m copies of the start point),
# 'vmap' (one primal rollout, tangents vmapped), 'reverse' (one primal rollout, one backward pass with an
# offset per policy), 'auto' (reverse for libraries of more than 16 policies, else rows).
TANGENT_LAYOUTS = ("auto", "rows", "vmap", "reverse", "forward")
# FilterInfo.rollouts: the predicted 'states' (P, N + 1, n) or only their 'positions' (P, N + 1, d), which
# is what markers and plots use (65 quadrotor rollouts: 6x less to copy out of the step every time).
ROLLOUT_OUTPUTS = ("states", "positions")
# The arithmetic of the sampled condition's rollouts (tangent_layout 'forward'): 'float64', or 'float32' in a
# frame centred on the robot (rollout.library_values_and_step_derivatives; H_T to ~1e-5 m, the QP in float64).
ROLLOUT_PRECISIONS = ("float64", "float32")
# Which policy PL-CBF applies when none is certified (every H_T <= 0): 'largest_h' (the paper's rule),
# 'latest_violation' (the one whose rollout first violates a constraint latest, ties by H_T, with
# hysteresis; methods/pl_cbf.py, select_uncertified), 'held_largest_h' (the largest H_T, the previous
# choice kept unless another's H_T is larger by uncertified_h_hysteresis; select_held).
UNCERTIFIED_SELECTIONS = ("largest_h", "latest_violation", "held_largest_h")
STATEFUL_SELECTIONS = ("latest_violation", "held_largest_h")     # carry the previous choice (PLCBFState)


class FilterParams(NamedTuple):
    """Traced parameters: changing their values never recompiles (a change of structure does: e.g. state
    bounds or an obstacle_box appearing where there were none, since absent ones are None)."""

    alphas: jnp.ndarray            # (P,)
    policy_params: tuple           # per policy group, dict of stacked arrays
    constraints: ConstraintParams
    u_min: jnp.ndarray             # (m,)
    u_max: jnp.ndarray             # (m,)
    fallback_u: jnp.ndarray        # (m,) command for non-finite state/snapshot
    barrier_margin: jnp.ndarray = 0.0   # () QP tightening eps: alpha (H - eps) (sampled-data robustness)
    # () s: with nothing certified (uncertified_selection 'latest_violation') the previous choice is kept
    # unless another policy's first violation comes at least this much later
    uncertified_hysteresis: jnp.ndarray = 0.0
    # () m: 'held_largest_h' keeps the previous choice unless another policy's H_T is larger by this much
    uncertified_h_hysteresis: jnp.ndarray = 0.0
    # () robust margin of the friction estimate: the rollouts use max(mu - this, friction_floor) (0: mu as given)
    friction_error_bound: jnp.ndarray = 0.0
    friction_floor: jnp.ndarray = 0.05  # () the lowest friction the robot can meet (the margin assumes no less)


class FilterInfo(NamedTuple):
    """Diagnostics of one step (arrays; P policies, N horizon steps).

    Attributes:
      H: (P,) H_T per policy. grad_H: (P, n) (NaN with gradient='lie'). LgH: (P, m) g^T grad H.
      LfH: (P,) grad H . f + dH/dt (cbf_condition 'sampled': their held-step equivalents, so that
      H + dt (LfH + LgH . u) is the linearised H_T one period later). safe: (P,) H > 0. volume: (P,) admissible fraction
      of the input box (0 for policies outside the safe set). selected: () index i*.
      u_policy: (P, m) pi_i(x). u_nom: (m,) nominal used. intervention: () ||u - u_nom||.
      qp_feasible: (). status: () Status code. rollouts: (P, N + 1, n) predicted states, or (P, N + 1, d)
      predicted positions with rollout_output 'positions' (SafetyFilter.rollout_positions reads either).
      verify_scale: () verify_step's l: 1 = the QP's input applied, 0 <= l < 1 = backtracked toward the
      policy's input (0: the policy's own input), -1 = no candidate met the exact condition (the one with
      the largest H_next was applied); 1 without verify_step.
    """

    H: jnp.ndarray
    grad_H: jnp.ndarray
    LgH: jnp.ndarray
    LfH: jnp.ndarray
    safe: jnp.ndarray
    volume: jnp.ndarray
    selected: jnp.ndarray
    u_policy: jnp.ndarray
    u_nom: jnp.ndarray
    intervention: jnp.ndarray
    qp_feasible: jnp.ndarray
    status: jnp.ndarray
    rollouts: jnp.ndarray
    verify_scale: jnp.ndarray = 1.0


@dataclasses.dataclass(frozen=True)
class FilterSpec:
    """Static structure of a filter (shapes, policy functions): changing it recompiles."""

    model: ControlAffineModel
    library: Library
    horizon_steps: int
    dt: float
    integrator: str = "rk4"
    max_obstacles: int = 8
    max_plan: int = 1
    max_path: int = 1
    unroll: int = 1
    qp_backend: str = "closed_form"
    qp_solver: str = "osqp"
    gradient: str = "lie"
    policy_hold: str = "zoh"
    cbf_condition: str = "continuous"
    tangent_layout: str = "auto"
    verify_step: bool = False
    rollout_output: str = "states"
    uncertified_selection: str = "largest_h"
    moving_obstacle_margin: float = 0.0     # m: every moving obstacle grown by this (pl_cbf.moving_margin_snapshot)
    rollout_precision: str = "float64"
    policy_chunk: int = 32

    def resolved_tangent_layout(self) -> str:
        """'rows', 'vmap', 'reverse' or 'forward' (rollout.library_values_and_step_derivatives); 'auto':
        'forward' (the fastest measured for every model and library size, bench/filter_step.py)."""
        if self.tangent_layout != "auto":
            return self.tangent_layout
        return "forward"

    def check(self) -> None:
        if self.integrator not in INTEGRATORS:
            raise ValueError(f"integrator: unknown '{self.integrator}' (known: {list(INTEGRATORS)})")
        if self.integrator == "exact" and (self.model.linear is None or self.policy_hold != "zoh"):
            raise ValueError(f"integrator: 'exact' needs a linear model (model '{self.model.name}' is "
                             f"{'linear' if self.model.linear is not None else 'not linear'}) and policy_hold 'zoh'")
        if self.horizon_steps < 1:
            raise ValueError("horizon: must be at least one step (horizon >= dt)")
        if not self.dt > 0:
            raise ValueError("dt: must be > 0")
        if self.max_obstacles < 1:
            raise ValueError("max_obstacles: must be >= 1")
        if self.max_plan < 1:
            raise ValueError("max_plan: must be >= 1")
        if self.max_path < 1:
            raise ValueError("max_path: must be >= 1")
        if self.policy_hold not in POLICY_HOLDS:
            raise ValueError(f"policy_hold: unknown '{self.policy_hold}' (known: {list(POLICY_HOLDS)})")
        if self.gradient not in GRADIENT_MODES:
            raise ValueError(f"gradient: unknown '{self.gradient}' (known: {list(GRADIENT_MODES)})")
        if self.cbf_condition not in CBF_CONDITIONS:
            raise ValueError(f"cbf_condition: unknown '{self.cbf_condition}' (known: {list(CBF_CONDITIONS)})")
        if self.cbf_condition == "sampled" and self.gradient != "lie":
            raise ValueError("gradient: cbf_condition 'sampled' differentiates with respect to the held input only; "
                             "use gradient 'lie'")
        if self.rollout_output not in ROLLOUT_OUTPUTS:
            raise ValueError(f"rollout_output: unknown '{self.rollout_output}' (known: {list(ROLLOUT_OUTPUTS)})")
        if self.verify_step and (self.cbf_condition != "sampled" or self.qp_backend != "closed_form"):
            raise ValueError("verify_step: needs cbf_condition 'sampled' and qp_backend 'closed_form'")
        if self.uncertified_selection not in UNCERTIFIED_SELECTIONS:
            raise ValueError(f"uncertified_selection: unknown '{self.uncertified_selection}' "
                             f"(known: {list(UNCERTIFIED_SELECTIONS)})")
        if not (np.isfinite(self.moving_obstacle_margin) and self.moving_obstacle_margin >= 0):
            raise ValueError(f"moving_obstacle_margin: must be a finite number >= 0, got {self.moving_obstacle_margin!r}")
        if self.tangent_layout not in TANGENT_LAYOUTS:
            raise ValueError(f"tangent_layout: unknown '{self.tangent_layout}' (known: {list(TANGENT_LAYOUTS)})")
        if not (isinstance(self.policy_chunk, (int, np.integer)) and self.policy_chunk >= 0):
            raise ValueError(f"policy_chunk: must be an integer >= 0, got {self.policy_chunk!r}")
        if self.rollout_precision not in ROLLOUT_PRECISIONS:
            raise ValueError(f"rollout_precision: unknown '{self.rollout_precision}' (known: {list(ROLLOUT_PRECISIONS)})")
        if self.rollout_precision == "float32" and (self.cbf_condition != "sampled"
                                                    or self.resolved_tangent_layout() != "forward"):
            raise ValueError("rollout_precision: 'float32' needs cbf_condition 'sampled' and tangent_layout 'forward'")
        if self.qp_backend not in QP_BACKENDS:
            raise ValueError(f"qp_backend: unknown '{self.qp_backend}' (known: {list(QP_BACKENDS)})")


def _all_finite(*trees):
    leaves = [jnp.all(jnp.isfinite(leaf)) for t in trees for leaf in jax.tree_util.tree_leaves(t)
              if jnp.issubdtype(jnp.asarray(leaf).dtype, jnp.floating)]
    return jnp.all(jnp.stack(leaves))


def _context(spec: FilterSpec, params: FilterParams, x, snapshot: Snapshot, u_nom, plan, plan_len, path, path_len):
    """Sanitised inputs (non-finite values zeroed so every intermediate stays finite; the output is
    overridden by the fault rules anyway), the Env and the PolicyContext of one step."""
    x_ok = jnp.all(jnp.isfinite(x))
    snap_ok = _all_finite(snapshot.obstacles, snapshot.friction)
    x = jnp.where(x_ok, x, 0.0)
    mu = jnp.where(snap_ok, snapshot.friction, 1.0)
    e_mu = jnp.asarray(params.friction_error_bound, mu.dtype)
    mu = jnp.where(e_mu > 0, jnp.maximum(mu - e_mu, jnp.asarray(params.friction_floor, mu.dtype)), mu)
    snapshot = Snapshot(jnp.where(snap_ok, snapshot.obstacles, 0.0), snapshot.obstacle_mask, mu)
    u_nom_clean = jnp.where(jnp.isfinite(u_nom), u_nom, 0.0)
    plan = jnp.where(jnp.isfinite(plan), plan, 0.0)
    d = len(spec.model.position_indices)
    path = jnp.zeros((1, d), x.dtype) if path is None else jnp.where(jnp.isfinite(path), path, 0.0)
    path_len = jnp.asarray(0 if path_len is None else path_len)
    ctx = PolicyContext(params.u_min, params.u_max, u_nom_clean, plan, jnp.abs(plan_len), plan_len > 0,
                        snapshot.friction, path, path_len)
    return x, snapshot, Env(mu=snapshot.friction), ctx


def as_path(path, d: int) -> np.ndarray:
    """(W, d) waypoints from (W, d) or (W, 3) positions (z dropped for planar models); raises ValueError."""
    arr = np.asarray(path, dtype=float)
    if arr.ndim != 2 or arr.shape[1] not in (d, 3):
        raise ValueError(f"path: must be (W, {d}) or (W, 3) waypoint positions, got shape {arr.shape}")
    return arr[:, :d]



class HostFilter:
    """Host side of a jitted method: validates and pads the NumPy inputs, calls the jitted step once
    and unpacks one flat output buffer. Subclasses set ``spec``, ``params`` and ``policy_names``."""

    def _init_host(self, spec: FilterSpec, params: FilterParams):
        spec.check()
        from ..precision import warn_if_float32

        warn_if_float32()
        self.spec = spec
        self.params = params
        self.policy_names = spec.library.names
        self._layout = None      # (shape, dtype) of each output leaf, from the first call

    @property
    def params(self) -> FilterParams:
        return self._params

    @params.setter
    def params(self, value: FilterParams):
        """Replace the traced parameters (same shapes): leaves become strongly typed arrays, so a
        Python float, np.float64 or array all hit the same compiled step."""
        self._params = jax.tree_util.tree_map(lambda v: jnp.asarray(np.asarray(v)), value)

    @staticmethod
    def _normalise_snapshot(s: Snapshot) -> Snapshot:
        return Snapshot(np.asarray(s.obstacles, dtype=np.float64), np.asarray(s.obstacle_mask, dtype=bool),
                        np.asarray(s.friction, dtype=np.float64))

    @property
    def n(self):
        return self.spec.model.n

    @property
    def m(self):
        return self.spec.model.m

    def rollout_positions(self, info) -> np.ndarray:
        """(P, N + 1, d) predicted positions of every policy from a FilterInfo of this filter."""
        ro = np.asarray(info.rollouts)
        if self.spec.rollout_output == "positions":
            return ro
        return ro[:, :, list(self.spec.model.position_indices)]

    def empty_snapshot(self, friction: float = 1.0) -> Snapshot:
        return make_snapshot(None, friction, self.spec.max_obstacles)

    def _plan_arrays(self, u_nom, plan):
        """Padded plan and its length; a negative length flags 'no plan' (row 0 = u_nom)."""
        padded = np.zeros((self.spec.max_plan, self.m))
        if plan is None or len(plan) == 0:
            padded[0] = u_nom
            return padded, np.int32(-1)
        plan = np.asarray(plan, float).reshape(-1, self.m)[: self.spec.max_plan]
        padded[: len(plan)] = plan
        return padded, np.int32(len(plan))

    def _path_arrays(self, path):
        """Padded nominal path (max_path, d) and its length. A longer path keeps its newest rows
        (the current target last)."""
        d = len(self.spec.model.position_indices)
        padded = np.zeros((self.spec.max_path, d))
        if path is None or len(path) == 0:
            return padded, np.int32(0)
        path = as_path(path, d)[-self.spec.max_path:]
        padded[: len(path)] = path
        return padded, np.int32(len(path))

    def _inputs(self, x, snapshot, u_nom, plan, path):
        """(params, x, snapshot, u_nom, plan, plan_len, path, path_len) as the jitted step takes them."""
        x = np.asarray(x, dtype=np.float64).reshape(self.n)
        u_nom = np.asarray(u_nom, dtype=np.float64).reshape(self.m)
        plan_arr, plan_len = self._plan_arrays(u_nom, plan)
        path_arr, path_len = self._path_arrays(path)
        return (self.params, x, self._normalise_snapshot(snapshot), u_nom, plan_arr, plan_len, path_arr, path_len)

    def _call_packed(self, jitted, pure, args, leaves: bool = False):
        """Run ``jitted(*args)`` (which returns _pack(pure(*args))) and unpack on the host: (u, FilterInfo),
        or with leaves=True the list of output leaves (methods that return more, e.g. their state)."""
        if self._layout is None:
            flat, self._layout = _first_call(jitted, pure, args)
        else:    # One device-to-host copy of one flat buffer (13 separate leaves cost ~0.2 ms here).
            flat = np.asarray(jitted(*args))
        return _unpack_leaves(flat, self._layout) if leaves else _unpack(flat, self._layout)

    def timed_step(self, x, snapshot, u_nom, plan=None, path=None):
        """step() plus its wall time in ms (blocking until the result is ready)."""
        t0 = time.perf_counter()
        u, info = self.step(x, snapshot, u_nom, plan, path)
        return u, info, (time.perf_counter() - t0) * 1e3


_TRACED = threading.local()     # the layout _pack saw when it was last traced (on this thread)


def _first_call(jitted, pure, args):
    """(flat output, layout) of the first call of ``jitted`` (= _pack(pure(*args))).

    The layout is the one _pack recorded while this call traced it, so the step is traced once; tracing
    the large quadrotor step a second time (jax.eval_shape) cost ~5 s per filter. ``pure`` is traced
    with eval_shape only when this call did not trace (jitted already traced elsewhere)."""
    _TRACED.layout = None
    flat = np.asarray(jitted(*args))
    layout = _TRACED.layout
    if layout is None or (layout[-1][1] if layout else 0) != flat.size:
        layout = _layout_of(jax.tree_util.tree_leaves(jax.eval_shape(pure, *args)))
    return flat, layout


def _pack(out):
    """(u, FilterInfo) -> one flat float buffer (bools and small ints are exact in it). At trace time it
    records the leaves' layout for _first_call."""
    leaves = jax.tree_util.tree_leaves(out)
    _TRACED.layout = _layout_of(leaves)
    dtype = jnp.result_type(float)
    return jnp.concatenate([jnp.ravel(leaf).astype(dtype) for leaf in leaves])


def _layout_of(leaves):
    """Per output leaf of _pack: (start, stop, shape, dtype or None when no cast is needed)."""
    layout, o = [], 0
    flat_dtype = np.dtype(jnp.result_type(float))
    for leaf in leaves:
        shape, dtype = tuple(leaf.shape), np.dtype(leaf.dtype)
        size = int(np.prod(shape, dtype=int))
        layout.append((o, o + size, shape, None if dtype == flat_dtype else dtype))
        o += size
    return layout


def _unpack_leaves(flat: np.ndarray, layout) -> list:
    """Inverse of _pack on the host: the output leaves as NumPy arrays with their original dtypes.

    The slices are precomputed (_layout_of): this runs on every step, and per-leaf shape
    arithmetic cost ~0.15 ms of Python here.
    """
    return [flat[a:b].reshape(shape) if dtype is None else flat[a:b].reshape(shape).astype(dtype)
            for a, b, shape, dtype in layout]


def _unpack(flat: np.ndarray, layout):
    """(u, FilterInfo) of NumPy arrays from a _pack'ed (u, FilterInfo)."""
    leaves = _unpack_leaves(flat, layout)
    return leaves[0], FilterInfo(*leaves[1:])


def make_params(model: ControlAffineModel, library: Library, robot_radius: float = 0.0, halfplanes=None,
                state_lower=None, state_upper=None, fallback_u=None, barrier_margin: float = 0.0,
                obstacle_box=None, sensing_range: float = 0.0, unseen_obstacle_speed: float = 0.0,
                unseen_obstacle_radius: float = 0.0, unseen_obstacle_window: float = np.inf,
                uncertified_hysteresis: float = 0.0, uncertified_h_hysteresis: float = 0.0,
                position_error_bound: float = 0.0, obstacle_position_error_bound: float = 0.0,
                obstacle_velocity_error_bound: float = 0.0, friction_error_bound: float = 0.0,
                friction_floor: float = 0.05, map_obstacles_exact: bool = False) -> FilterParams:
    """Assemble FilterParams from a model, a validated library and constraint settings (sensing_range > 0:
    the sensing frontier, constraints.frontier_value; the error bounds: the robust margin,
    constraints.error_margin)."""
    fb = np.zeros(model.m) if fallback_u is None else np.asarray(fallback_u, float)
    if fb.shape != (model.m,) or not np.all(np.isfinite(fb)):
        raise ValueError(f"fallback_command: must be {model.m} finite numbers")
    cp = make_constraint_params(model.n, robot_radius, halfplanes, state_lower, state_upper, obstacle_box,
                                sensing_range, unseen_obstacle_speed, unseen_obstacle_radius, unseen_obstacle_window,
                                position_error_bound, obstacle_position_error_bound, obstacle_velocity_error_bound,
                                map_obstacles_exact)
    if not (np.isfinite(uncertified_hysteresis) and uncertified_hysteresis >= 0):
        raise ValueError(f"uncertified_hysteresis: must be a finite number >= 0 s, got {uncertified_hysteresis!r}")
    if not (np.isfinite(uncertified_h_hysteresis) and uncertified_h_hysteresis >= 0):
        raise ValueError(f"uncertified_h_hysteresis: must be a finite number >= 0 m, got {uncertified_h_hysteresis!r}")
    if not barrier_margin >= 0:
        raise ValueError("barrier_margin: must be >= 0")
    if not (np.isfinite(friction_error_bound) and friction_error_bound >= 0):
        raise ValueError(f"friction_error_bound: must be a finite number >= 0, got {friction_error_bound!r}")
    if not (np.isfinite(friction_floor) and friction_floor > 0):
        raise ValueError(f"friction_floor: must be a finite number > 0, got {friction_floor!r}")
    return FilterParams(jnp.asarray(library.alphas), library.params, cp, jnp.asarray(model.u_min, dtype=float),
                        jnp.asarray(model.u_max, dtype=float), jnp.asarray(fb), jnp.asarray(float(barrier_margin)),
                        jnp.asarray(float(uncertified_hysteresis)), jnp.asarray(float(uncertified_h_hysteresis)),
                        jnp.asarray(float(friction_error_bound)), jnp.asarray(float(friction_floor)))
