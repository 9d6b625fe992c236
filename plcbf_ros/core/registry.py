"""Fallback policies pi(x, k, params, ctx) and the policy library Pi (paper eq. 8).

A policy is a pure function of the state x (n,), the rollout step index k (), its own
parameters (a dict of arrays) and a PolicyContext (input box, the nominal command/plan).
Policy types are registered with a parameter schema; a library is built from a YAML list

    - {name: stop, type: stop, params: {v_eps: 0.1}, alpha: 1.0}

and validated eagerly: an unknown type, a missing or an extra parameter, or a wrong size
raises a ValueError naming the key (``library[2].params.goal``). Policies are stacked and vmapped
inside one scan over the horizon: up to SINGLE_GROUP_MAX policies as one dispatching group, larger
libraries as one group per type, so a 64-maneuver library costs one vmapped rollout.
"""
from __future__ import annotations

import dataclasses
from typing import Callable, NamedTuple

import jax.numpy as jnp
import numpy as np

from ..models.base import ControlAffineModel


class PolicyContext(NamedTuple):
    """Traced inputs every policy may read.

    Attributes:
      u_min, u_max: (m,) input box.
      u_nom: (m,) the nominal command received this step.
      plan: (K, m) the nominal planner's planned input sequence (row 0 = now); plan_len () valid rows.
      has_plan: () True when the planner sent a plan (else plan = [u_nom]).
      mu: () friction estimate of the snapshot (friction-aware policies may use it).
      path: (W, d) the nominal planner's waypoints (nominal_path), oldest first, the last valid row
        its current target; path_len () valid rows (0: no path). Read by waypoint-following policies.
    """

    u_min: jnp.ndarray
    u_max: jnp.ndarray
    u_nom: jnp.ndarray
    plan: jnp.ndarray
    plan_len: jnp.ndarray
    has_plan: jnp.ndarray = True
    mu: jnp.ndarray = 1.0
    path: jnp.ndarray = None
    path_len: jnp.ndarray = 0


@dataclasses.dataclass(frozen=True)
class PolicyType:
    """A registered policy type.

    Attributes:
      fn: pi(x, k, params, ctx) -> u (m,) (clipped to the box by the rollout); for a stateful type
        pi(x, k, params, ctx, s) -> (u, s_next) with a scalar memory s carried along the rollout.
      schema: parameter name -> shape kind: 'scalar', 'input' (m,), 'position' (d,), 'state' (n,).
      models: model names it applies to (None = any model).
      defaults: optional default values for parameters.
      expand: optional (params dict, count) -> list of count params dicts: lets a library entry say
        ``count: P`` (e.g. P headings uniformly spaced on [0, 2 pi)).
      init_state: for stateful types, (params, ctx) -> s_0 (scalar) at the rollout start.
      doc: parameter name -> (units, what it means): the policy catalogue (policies/catalogue.py,
        docs/policies.md) is generated from it, the function's docstring and the schema.
    """

    fn: Callable
    schema: dict
    models: tuple | None = None
    defaults: dict = dataclasses.field(default_factory=dict)
    expand: Callable | None = None
    init_state: Callable | None = None
    doc: dict = dataclasses.field(default_factory=dict)

    @property
    def stateful(self) -> bool:
        return self.init_state is not None


# type name -> PolicyType (the first registration of the name); _VARIANTS holds every registration by
# (type name, model name) so that one name (``stop``) can have one implementation per model.
POLICY_TYPES: dict = {}
_VARIANTS: dict = {}


def register_policy(type_name: str, schema: dict, models=None, defaults=None, expand=None, init_state=None,
                    doc=None):
    """Decorator registering a policy function under ``type_name`` (for ``models``, or any model);
    ``doc``: {parameter: (units, meaning)} for every parameter of ``schema``."""

    def deco(fn):
        ptype = PolicyType(fn, dict(schema), None if models is None else tuple(models), dict(defaults or {}),
                           expand, init_state, dict(doc or {}))
        POLICY_TYPES.setdefault(type_name, ptype)
        for model_name in (ptype.models or (None,)):
            _VARIANTS[(type_name, model_name)] = ptype
        return fn

    return deco


def resolve_policy_type(type_name: str, model_name: str) -> PolicyType | None:
    """The PolicyType registered under ``type_name`` for ``model_name`` (or for any model)."""
    if (type_name, model_name) in _VARIANTS:
        return _VARIANTS[(type_name, model_name)]
    if (type_name, None) in _VARIANTS:
        return _VARIANTS[(type_name, None)]
    if type_name in POLICY_TYPES and POLICY_TYPES[type_name].models is None:
        return POLICY_TYPES[type_name]
    return None


def _models_of(type_name: str) -> list:
    return sorted({m for (t, m) in _VARIANTS if t == type_name and m is not None})


# ----------------------------------------------------------------------------------------------
# Generic policies
# ----------------------------------------------------------------------------------------------
@register_policy("nominal", schema={"hold_last": "scalar"}, defaults={"hold_last": 1.0},
                 doc={"hold_last": ("flag", "past the plan's end: 1 holds its last input, 0 gives zero input")})
def nominal_plan(x, k, params, ctx: PolicyContext):
    """pi_nom: the nominal plan rolled out open loop (one row per filter step dt).

    Past the plan's end the last input is held (hold_last = 1) or the input is zero (hold_last = 0,
    for rate inputs: keep the actuators where they are). Without a plan (row 0 = u_nom) this holds
    the current nominal command, so pi_nom(x_0) = u_nom and, when its rollout is certified, the QP
    returns u_nom (Sec. V-D).
    """
    idx = jnp.clip(k, 0, jnp.maximum(ctx.plan_len - 1, 0))
    past_end = k >= ctx.plan_len
    return jnp.where(past_end & (params.get("hold_last", 1.0) < 0.5), 0.0, ctx.plan[idx])


@register_policy("constant_input", schema={"u": "input"}, doc={"u": ("input units", "the input applied")})
def constant_input(x, k, params, ctx):
    """A constant input (e.g. the double integrator's pi_up = [0, +a_max]); clipped to the box."""
    return params["u"]


# ----------------------------------------------------------------------------------------------
# Library
# ----------------------------------------------------------------------------------------------
@dataclasses.dataclass(frozen=True)
class PolicyGroup:
    """Policies of one type, stacked: ``indices`` are their positions in the library.

    ``init_state`` is None for memoryless groups; otherwise fn is pi(x, k, p, ctx, s) -> (u, s_next)
    and init_state(p, ctx) -> s_0 (see PolicyType).
    """

    type_name: str
    fn: Callable
    indices: tuple
    init_state: Callable | None = None

    @property
    def stateful(self) -> bool:
        return self.init_state is not None


@dataclasses.dataclass(frozen=True)
class Library:
    """A validated policy library.

    Attributes:
      names: policy names in library order.
      types: policy type per entry.
      groups: static grouping (one dispatching group for small libraries, one group per type above
        SINGLE_GROUP_MAX policies), vmapped together inside one scan.
      params: per group, a dict of stacked arrays (traced): ``_index``, ``_type`` and one
        sub-dict of (P, ...) parameter arrays per policy type.
      alphas: (P,) class-K gains, alpha(H) = alpha * H.
      order: (P,) permutation mapping concatenated group outputs back to library order.
    """

    names: tuple
    types: tuple
    groups: tuple
    params: tuple
    alphas: np.ndarray
    order: np.ndarray

    def __len__(self):
        return len(self.names)

    def index(self, name: str) -> int:
        return self.names.index(name)


def _shape_for(kind: str, model: ControlAffineModel):
    return {"scalar": (), "input": (model.m,), "position": (len(model.position_indices),),
            "state": (model.n,)}[kind]


def _lookup_type(type_name: str, model: ControlAffineModel, where: str, name: str = "") -> PolicyType:
    if type_name not in POLICY_TYPES:
        valid = sorted(t for t in POLICY_TYPES if resolve_policy_type(t, model.name) is not None)
        raise ValueError(f"{where}.type: unknown policy type '{type_name}'" + (f" of policy '{name}'" if name else "")
                         + f" (types for model '{model.name}': {valid})")
    ptype = resolve_policy_type(type_name, model.name)
    if ptype is None:
        ptype = POLICY_TYPES[type_name]
        applies = _models_of(type_name) or list(ptype.models or [])
        raise ValueError(f"{where}.type: policy type '{type_name}' does not apply to model '{model.name}' "
                         f"(applies to {applies})")
    return ptype


def _expand_count(entry: dict, ptype: PolicyType, type_name: str, where: str):
    """[(name, params)] for one library entry: itself, or ``count`` generated policies."""
    name = str(entry["name"])
    given = entry.get("params") or {}
    if "count" not in entry:
        return [(name, given)]
    count = entry["count"]
    if ptype.expand is None:
        raise ValueError(f"{where}.count: policy type '{type_name}' has no 'count' expansion")
    if isinstance(count, bool) or not isinstance(count, int) or count < 1:
        raise ValueError(f"{where}.count: must be an integer >= 1, got {count!r}")
    if not isinstance(given, dict):
        raise ValueError(f"{where}.params: must be a mapping")
    width = len(str(count - 1))
    try:
        expanded = ptype.expand(dict(given), count)
    except (TypeError, ValueError) as exc:
        raise ValueError(f"{where}.params: cannot expand 'count' for type '{type_name}': {exc}") from None
    return [(f"{name}_{i:0{width}d}", p) for i, p in enumerate(expanded)]


def build_library(entries, model: ControlAffineModel, default_alpha: float = 1.0, key: str = "library") -> Library:
    """Validate a list of policy entries (dicts with name, type, params, optional alpha and count).

    ``count: P`` (types with an expansion, e.g. ``heading``) stands for P policies named
    ``<name>_<i>`` whose parameters the type generates from the entry's ``params``.
    """
    if not isinstance(entries, (list, tuple)) or len(entries) == 0:
        raise ValueError(f"{key}: must be a non-empty list of policies")
    names, types, values, alphas = [], [], [], []
    ptypes = {}
    for i, entry in enumerate(entries):
        where = f"{key}[{i}]"
        if not isinstance(entry, dict):
            raise ValueError(f"{where}: must be a mapping with name, type, params")
        extra = set(entry) - {"name", "type", "params", "alpha", "count"}
        if extra:
            raise ValueError(f"{where}: unknown key(s) {sorted(extra)} (allowed: name, type, params, alpha, count)")
        for req in ("name", "type"):
            if req not in entry:
                raise ValueError(f"{where}.{req}: missing")
        type_name = str(entry["type"])
        ptype = _lookup_type(type_name, model, where, str(entry['name']))
        ptypes[type_name] = ptype
        alpha = entry.get("alpha", default_alpha)
        try:
            alpha = float(alpha)
        except (TypeError, ValueError):
            raise ValueError(f"{where}.alpha: must be a number, got {alpha!r}") from None
        if not alpha > 0:
            raise ValueError(f"{where}.alpha: must be > 0, got {alpha}")
        for name, given in _expand_count(entry, ptype, type_name, where):
            if name in names:
                raise ValueError(f"{where}.name: duplicate policy name '{name}'")
            if not isinstance(given, dict):
                raise ValueError(f"{where}.params: must be a mapping")
            extra = set(given) - set(ptype.schema)
            if extra:
                raise ValueError(f"{where}.params.{sorted(extra)[0]}: unknown parameter for type '{type_name}' "
                                 f"(expected {sorted(ptype.schema)})")
            vals = {}
            for pname, kind in ptype.schema.items():
                if pname not in given and pname not in ptype.defaults:
                    raise ValueError(f"{where}.params.{pname}: missing (type '{type_name}' needs "
                                     f"{sorted(ptype.schema)})")
                raw = given.get(pname, ptype.defaults.get(pname))
                try:
                    arr = np.asarray(raw, dtype=np.float64)
                except (TypeError, ValueError):
                    raise ValueError(f"{where}.params.{pname}: must be numeric, got {raw!r}") from None
                shape = _shape_for(kind, model)
                if arr.shape != shape:
                    raise ValueError(f"{where}.params.{pname}: expected shape {shape} ({kind}), got {arr.shape}")
                if not np.all(np.isfinite(arr)):
                    raise ValueError(f"{where}.params.{pname}: must be finite")
                vals[pname] = arr
            names.append(name)
            types.append(type_name)
            values.append(vals)
            alphas.append(alpha)
    type_list = tuple(dict.fromkeys(types))
    if len(names) <= SINGLE_GROUP_MAX or len(type_list) == 1:
        members = [("library", type_list, list(range(len(names))))]
    else:   # one group per type: each policy function runs only for its own policies
        members = [(t, (t,), [i for i, ti in enumerate(types) if ti == t]) for t in type_list]
    groups, params, concat = [], [], []
    for label, tl_names, idx in members:
        merged = {"_index": jnp.asarray(idx, dtype=jnp.int32),
                  "_type": jnp.asarray([tl_names.index(types[i]) for i in idx], dtype=jnp.int32)}
        for type_name in tl_names:
            first = next(i for i in idx if types[i] == type_name)   # rows of other types get valid values
            rows = [values[i] if types[i] == type_name else values[first] for i in idx]
            merged[type_name] = {p: jnp.asarray(np.stack([r[p] for r in rows])) for p in ptypes[type_name].schema}
        fn, init = _dispatcher(tl_names, [ptypes[t] for t in tl_names])
        groups.append(PolicyGroup(label, fn, tuple(idx), init))
        params.append(merged)
        concat.extend(idx)
    order = np.argsort(np.asarray(concat))     # library index i sits at position order[i] of the concatenation
    return Library(tuple(names), tuple(types), tuple(groups), tuple(params), np.asarray(alphas, float), order)


# Libraries up to this size run as one dispatching group (every type evaluated for every policy, one
# fused body: fastest for small libraries, where the scan's per-iteration cost dominates); larger
# mixed libraries get one group per type, so each policy function runs only for its own policies.
SINGLE_GROUP_MAX = 16


def _dispatcher(type_list, ptypes):
    """One policy function for a group of types: evaluate each type, select by ``_type``.

    All policies then share one vmapped rollout whose elementwise work XLA fuses; this measured
    about 2.5x faster on CPU than one vmapped rollout per policy type (the scan's per-iteration
    cost grows with the number of separate computations in its body).

    Returns (fn, init_state): with no stateful type, fn is pi(x, k, params, ctx) and init_state None;
    otherwise fn is pi(x, k, params, ctx, s) -> (u, s_next) (memoryless types keep s).
    """
    fns = [pt.fn for pt in ptypes]
    if not any(pt.stateful for pt in ptypes):
        def pi(x, k, params, ctx):
            u = fns[0](x, k, params[type_list[0]], ctx)
            for t, fn in enumerate(fns[1:], start=1):
                u = jnp.where(params["_type"] == t, fn(x, k, params[type_list[t]], ctx), u)
            return u

        return pi, None

    def one(t, x, k, params, ctx, s):
        pt = ptypes[t]
        if pt.stateful:
            return pt.fn(x, k, params[type_list[t]], ctx, s)
        return pt.fn(x, k, params[type_list[t]], ctx), s

    def pi_state(x, k, params, ctx, s):
        u, s_next = one(0, x, k, params, ctx, s)
        for t in range(1, len(ptypes)):
            ut, st = one(t, x, k, params, ctx, s)
            sel = params["_type"] == t
            u, s_next = jnp.where(sel, ut, u), jnp.where(sel, st, s_next)
        return u, s_next

    def init_state(params, ctx):
        s0 = jnp.zeros(())
        for t, pt in enumerate(ptypes):
            if pt.stateful:
                s0 = jnp.where(params["_type"] == t, jnp.asarray(pt.init_state(params[type_list[t]], ctx), float), s0)
        return s0

    return pi_state, init_state

