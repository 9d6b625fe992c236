"""Hamilton-Jacobi viability kernel of the planar double integrator (reference for the paper's Fig. 1).

Model (paper eq. 21): x = [px, py, vx, vy], p' = v, v' = u, u in U = [-a_max, a_max]^2. Constraint
h(x) = ||p|| - R (R = obstacle radius + robot radius). The viability kernel is

    K = {x0 : some admissible u(.) keeps h(x(t)) >= 0 for all t >= 0}.

It is computed on the full 4-D state grid with ``hj_reachability`` as the zero superlevel set of the
backward-reachable-tube value function

    V(x, t) = max_{u(.)} min_{s in [t, 0]} h(x(s)),   t <= 0,   V(x, 0) = h(x),

the viscosity solution of the HJ variational inequality (control maximises, no disturbance)

    dV/dt + min(0, max_{u in U} grad V . f(x, u)) = 0,

i.e. ``hj.solve`` with ``hamiltonian_postprocessor=hj.solver.backwards_reachable_tube`` (the
``min(0, .)``), WENO5 + TVD-RK3 ("very_high"), run from t = 0 down to t = -T. K is approximated by
{V(x, -T) > 0}: V is non-increasing in T and stops changing once T exceeds the longest time a state
of the grid needs to come to rest (|v| / a_max <= 6 s on the default grid); the solve records the last
change as a convergence measure.

Domain choice. The grid is px in [-14, 6], py in [-7, 7], vx, vy in [-3, 3] (R = 1.5 or 1.55, a_max
0.5). The figure slice is p in [-10, 2] x [-4, 4] at v = (2, 0). From it the robot needs <= 4 m
(v^2 / 2 a_max) and 4 s to stop, swerving cannot raise |vy| above 2 m/s in that time, and the
stopping points have px <= 6: the exact trajectories that decide the slice stay inside the grid,
and the grid boundary (``extrapolate_away_from_zero`` padding) is 4 m behind the slice's rear edge
and 3 m to its sides. Measured once on a coarse grid (21 nodes per axis over the default domain:
cells 1.0 / 0.7 / 0.3 / 0.3 m, m/s; R = 1.5): enlarging the domain at the same nodes to px [-18, 10],
py [-10.5, 10.5], vx, vy [-4.5, 4.5] (29 x 31 x 31 x 31 nodes, 54 s) leaves the slice kernel fraction
unchanged (94.415 % both) and V on the 858 common nodes around the slice (px [-10, 2], |py| <= 4,
|vx - 2| <= 0.3, |vy| <= 0.3) changes by at most 2.2e-3 (no sign change), while V near the old
boundary changes by up to 0.29. So the slice is not affected by the grid boundary.

Precision. The solve runs in float32 even when the calling program has enabled jax x64 globally
(``plcbf_ros.precision.enable_x64``, as our test suite does): ``compute`` wraps it in the
``jax.enable_x64(False)`` context manager, which in jax 0.9.2 does re-trace the jitted solver in
float32 (measured: float32 output, bit-identical to a solve in a fresh float32-only process).

Run time scales with nodes^(5/4) (finer cells also shorten the CFL step): on the idle 2-core VM
~6 s at 21^4 and ~205 s at 41^4 (so ~530 s at 51^4); see ``docs/results/hj_grid_study.md`` for the study
(slice kernel fraction 94.15 / 94.15 / 94.28 % at 31 / 41 / 51 nodes per axis for R = 1.5, 93.85 %
at all three for R = 1.55).
"""
from __future__ import annotations

import argparse
import dataclasses
import hashlib
import json
import math
import os
import sys
import time
from pathlib import Path
from typing import Callable

import numpy as np

FORMAT_VERSION = 1  # part of KernelSpec.key(): bump when the solver setup changes
DIM = 4
SLICE_VELOCITY = (2.0, 0.0)
SLICE_X = (-10.0, 2.0)
SLICE_Y = (-4.0, 4.0)
SLICE_STEP = 0.25


def _as_int(v) -> int:
    """An integer-valued number as int (41, 41.0, np.int64(41)); ValueError otherwise (41.5, True)."""
    if isinstance(v, (bool, np.bool_)) or float(v) != int(v):
        raise ValueError(v)
    return int(v)


@dataclasses.dataclass(frozen=True)
class KernelSpec:
    """What to compute: model parameters (a_max, radius R), the 4-D grid (``points`` nodes per axis
    over the box [lower, upper], endpoints included; axis order px, py, vx, vy), the horizon T [s]
    and ``time_samples`` output times evenly spaced in [-T, 0] (the last gap is the convergence
    check's dT)."""
    a_max: float = 0.5
    radius: float = 1.5
    points: tuple = (41, 41, 41, 41)
    lower: tuple = (-14.0, -7.0, -3.0, -3.0)
    upper: tuple = (6.0, 7.0, 3.0, 3.0)
    horizon: float = 8.0
    time_samples: int = 9

    def __post_init__(self):
        def number(name, positive=True):
            v = getattr(self, name)
            try:
                f = float(v)
            except (TypeError, ValueError):
                raise ValueError(f"KernelSpec.{name} must be a number, got {v!r}") from None
            if not math.isfinite(f) or (positive and f <= 0):
                raise ValueError(f"KernelSpec.{name} must be finite and > 0, got {v!r}")
            object.__setattr__(self, name, f)

        def vector(name, cast, what="numbers"):
            v = getattr(self, name)
            try:
                t = tuple(cast(e) for e in v)
            except (TypeError, ValueError):
                raise ValueError(f"KernelSpec.{name} must be a sequence of {DIM} {what}, got {v!r}") from None
            if len(t) != DIM:
                raise ValueError(f"KernelSpec.{name} must have {DIM} entries (px, py, vx, vy), got {len(t)}")
            object.__setattr__(self, name, t)
            return t

        number("a_max")
        number("radius")
        number("horizon")
        pts = vector("points", _as_int, "integers")
        if min(pts) < 5:
            raise ValueError(f"KernelSpec.points must be >= 5 per axis (WENO5 stencil), got {pts}")
        lo, hi = vector("lower", float), vector("upper", float)
        if not all(math.isfinite(e) for e in lo + hi):
            raise ValueError(f"KernelSpec.lower/upper must be finite, got {lo}, {hi}")
        for i, (a, b) in enumerate(zip(lo, hi)):
            if not a < 0.0 < b:
                raise ValueError(f"KernelSpec.lower[{i}] < 0 < KernelSpec.upper[{i}] is required "
                                 f"(the disk and rest states must be on the grid), got {a}, {b}")
        for i in (0, 1):
            if not (lo[i] < -self.radius and hi[i] > self.radius):
                raise ValueError(f"KernelSpec.radius {self.radius} must fit inside the position box "
                                 f"(lower[{i}]={lo[i]}, upper[{i}]={hi[i]})")
        ts = self.time_samples
        if isinstance(ts, bool) or not isinstance(ts, (int, np.integer)) or ts < 2:
            raise ValueError(f"KernelSpec.time_samples must be an integer >= 2, got {ts!r}")
        object.__setattr__(self, "time_samples", int(ts))

    def as_dict(self) -> dict:
        return {f.name: (list(getattr(self, f.name)) if isinstance(getattr(self, f.name), tuple)
                         else getattr(self, f.name)) for f in dataclasses.fields(self)}

    def key(self) -> str:
        """Stable cache key: SHA-256 (first 16 hex digits) of the normalised fields and FORMAT_VERSION."""
        blob = json.dumps({"format": FORMAT_VERSION, **self.as_dict()}, sort_keys=True)
        return hashlib.sha256(blob.encode()).hexdigest()[:16]

    def axes(self) -> tuple:
        """The grid's coordinate vectors (float64), the same lattice as hj.Grid's (endpoints included)."""
        return tuple(np.linspace(a, b, n) for a, b, n in zip(self.lower, self.upper, self.points))

    def cell_sizes(self) -> tuple:
        return tuple((b - a) / (n - 1) for a, b, n in zip(self.lower, self.upper, self.points))


@dataclasses.dataclass(frozen=True, eq=False)
class Kernel:
    """V(x, -T) on the 4-D grid (float32, shape spec.points) with its axes, spec, the solve's wall
    time (JIT compile included) and ``convergence``: the output times, max_abs_change[k] =
    max |V(t_{k+1}) - V(t_k)| over the grid, node_fraction[k] = share of grid nodes with V > 0, and
    the last of those changes (``last_max_abs_change``, ``last_node_fraction_change``). ``host``: CPU
    count and 1-minute load average before/after the solve (run times on a shared machine vary)."""
    values: np.ndarray
    axes: tuple
    spec: KernelSpec
    run_time_s: float = float("nan")
    convergence: dict = dataclasses.field(default_factory=dict)
    host: dict = dataclasses.field(default_factory=dict)

    def __post_init__(self):
        shape = tuple(len(a) for a in self.axes)
        if np.shape(self.values) != shape or len(shape) != DIM:
            raise ValueError(f"Kernel.values shape {np.shape(self.values)} does not match the axes {shape}")

    def value_at(self, states) -> np.ndarray:
        """Multilinear (4-D tensor-product linear) interpolation of V(., -T) at ``states`` (..., 4).

        Exact at grid nodes and for any function that is affine in each coordinate separately.
        Convention: a state outside the grid box (beyond a relative 1e-9 tolerance on any axis) or
        with a non-finite coordinate gets NaN (so ``contains`` is False there)."""
        x = np.asarray(states, dtype=np.float64)
        if x.shape[-1:] != (DIM,):
            raise ValueError(f"states must have shape (..., {DIM}), got {x.shape}")
        flat = x.reshape(-1, DIM)
        base, frac, inside = [], [], np.ones(flat.shape[0], dtype=bool)
        for d, ax in enumerate(self.axes):
            lo, hi, n = float(ax[0]), float(ax[-1]), len(ax)
            tol = 1e-9 * (hi - lo)
            c = flat[:, d]
            inside &= (c >= lo - tol) & (c <= hi + tol)  # NaN compares False
            s = (np.clip(np.nan_to_num(c, nan=lo), lo, hi) - lo) / (hi - lo) * (n - 1)
            i = np.clip(np.floor(s).astype(np.int64), 0, n - 2)
            base.append(i)
            frac.append(s - i)
        v = np.asarray(self.values)
        out = np.zeros(flat.shape[0])
        for corner in range(1 << DIM):
            w = np.ones(flat.shape[0])
            idx = []
            for d in range(DIM):
                bit = (corner >> d) & 1
                w *= frac[d] if bit else 1.0 - frac[d]
                idx.append(base[d] + bit)
            out += w * v[tuple(idx)]
        out[~inside] = np.nan
        return out.reshape(x.shape[:-1])

    def contains(self, states) -> np.ndarray:
        """Membership in the kernel: value_at(states) > 0 (False outside the grid)."""
        with np.errstate(invalid="ignore"):
            return self.value_at(states) > 0.0


def _dynamics(a_max: float):
    """Eq. 21 as hj_reachability dynamics: f(x) + G_u u + G_d d with f = [vx, vy, 0, 0], G_u = [0; I2],
    control maximising V, and a zero disturbance (1-D box {0}, G_d = 0)."""
    import hj_reachability as hj
    import jax.numpy as jnp

    class PlanarDoubleIntegrator(hj.ControlAndDisturbanceAffineDynamics):
        def __init__(self):
            super().__init__("max", "min",
                             hj.sets.Box(jnp.full(2, -a_max, jnp.float32), jnp.full(2, a_max, jnp.float32)),
                             hj.sets.Box(jnp.zeros(1, jnp.float32), jnp.zeros(1, jnp.float32)))

        def open_loop_dynamics(self, state, time):
            return jnp.array([state[2], state[3], 0.0, 0.0], dtype=state.dtype)

        def control_jacobian(self, state, time):
            return jnp.array([[0.0, 0.0], [0.0, 0.0], [1.0, 0.0], [0.0, 1.0]], dtype=state.dtype)

        def disturbance_jacobian(self, state, time):
            return jnp.zeros((DIM, 1), dtype=state.dtype)

    return PlanarDoubleIntegrator()


def _x64(flag: bool):
    """jax's x64 context manager: ``jax.enable_x64`` (recent jax) or ``jax.experimental.enable_x64``
    (jax 0.4.x, the version requirements.txt pins)."""
    import jax

    try:
        return jax.enable_x64(flag)
    except AttributeError:
        from jax.experimental import enable_x64

        return enable_x64(flag)


def compute(spec: KernelSpec, progress_bar: bool = False) -> Kernel:
    """Solve the HJ variational inequality of the module docstring on spec's grid from t = 0 to -T in
    float32 (inside ``jax.enable_x64(False)``, whatever the global setting) and return the Kernel
    at t = -T with the run time and the convergence record over the ``time_samples`` outputs."""
    import jax
    import jax.numpy as jnp
    import hj_reachability as hj

    with _x64(False):
        dyn = _dynamics(spec.a_max)
        domain = hj.sets.Box(jnp.array(spec.lower, jnp.float32), jnp.array(spec.upper, jnp.float32))
        grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(domain, spec.points)
        h0 = jnp.linalg.norm(grid.states[..., :2], axis=-1) - jnp.float32(spec.radius)  # h(x) = ||p|| - R
        times = jnp.linspace(0.0, -spec.horizon, spec.time_samples, dtype=jnp.float32)
        settings = hj.SolverSettings.with_accuracy(
            "very_high", hamiltonian_postprocessor=hj.solver.backwards_reachable_tube)
        load_before = os.getloadavg()[0]
        t0 = time.perf_counter()
        vs = hj.solve(settings, dyn, grid, times, h0, progress_bar=progress_bar)
        vs = jax.block_until_ready(vs)
        run_time = time.perf_counter() - t0
        host = {"cpus": os.cpu_count(), "loadavg_1min_before": load_before, "loadavg_1min_after": os.getloadavg()[0],
                "jax": jax.__version__}
        vs = np.asarray(vs)
    if vs.dtype != np.float32:
        raise RuntimeError(f"HJ solve ran in {vs.dtype}, expected float32")
    if not np.all(np.isfinite(vs[-1])):
        raise RuntimeError("HJ solve produced non-finite values")
    change = [float(np.max(np.abs(vs[k + 1] - vs[k]))) for k in range(len(vs) - 1)]
    node_frac = [float(np.mean(v > 0)) for v in vs]
    conv = {"times": [float(t) for t in np.asarray(times)], "max_abs_change": change,
            "node_fraction": node_frac, "last_max_abs_change": change[-1],
            "last_node_fraction_change": node_frac[-1] - node_frac[-2],
            "last_dt": float(spec.horizon / (spec.time_samples - 1))}
    return Kernel(values=vs[-1].copy(), axes=spec.axes(), spec=spec, run_time_s=run_time, convergence=conv,
                  host=host)


def cache_path(spec: KernelSpec, cache_dir="out/hj_kernel") -> Path:
    return Path(cache_dir) / f"{spec.key()}.npz"


def save(kernel: Kernel, path) -> Path:
    """Write values, axes and a JSON metadata string (spec, key, run time, convergence) to an .npz,
    atomically (temporary file + rename)."""
    path = Path(path)
    path.parent.mkdir(parents=True, exist_ok=True)
    meta = {"format": FORMAT_VERSION, "key": kernel.spec.key(), "spec": kernel.spec.as_dict(),
            "run_time_s": kernel.run_time_s, "convergence": kernel.convergence, "host": kernel.host}
    tmp = path.with_name(path.name + f".tmp{os.getpid()}.npz")
    np.savez(tmp, values=np.asarray(kernel.values, np.float32),
             **{f"axis{d}": np.asarray(a, np.float64) for d, a in enumerate(kernel.axes)},
             meta=np.array(json.dumps(meta)))
    os.replace(tmp, path)
    return path


def load(path, spec: KernelSpec) -> Kernel:
    """Read a cache file written by ``save`` and check it against ``spec`` (format, key, fields,
    shapes, axes, float32, finite values); raises ValueError (or an I/O / format error) otherwise."""
    with np.load(path, allow_pickle=False) as z:
        meta = json.loads(str(z["meta"][()]))
        values = z["values"]
        axes = tuple(z[f"axis{d}"] for d in range(DIM))
    if meta.get("format") != FORMAT_VERSION or meta.get("key") != spec.key() or meta.get("spec") != spec.as_dict():
        raise ValueError("cache metadata does not match the spec")
    if values.dtype != np.float32 or values.shape != spec.points:
        raise ValueError(f"cached values have {values.dtype} {values.shape}, expected float32 {spec.points}")
    if any(a.shape != e.shape or not np.allclose(a, e, rtol=0, atol=1e-12) for a, e in zip(axes, spec.axes())):
        raise ValueError("cached axes do not match the spec")
    if not np.all(np.isfinite(values)):
        raise ValueError("cached values are not finite")
    return Kernel(values=values, axes=axes, spec=spec, run_time_s=float(meta["run_time_s"]),
                  convergence=dict(meta["convergence"]), host=dict(meta.get("host", {})))


def load_or_compute(spec: KernelSpec, cache_dir="out/hj_kernel", log: Callable = print) -> Kernel:
    """The kernel of ``spec`` from ``cache_dir/<spec.key()>.npz`` if that file is intact and matches
    the spec; otherwise (missing, corrupt, mismatching) compute it and (re)write the file."""
    path = cache_path(spec, cache_dir)
    if path.exists():
        try:
            kernel = load(path, spec)
            log(f"hj_kernel: loaded {path}")
            return kernel
        except Exception as e:  # noqa: BLE001 - any unreadable/mismatching file is recomputed
            log(f"hj_kernel: cache {path} rejected ({type(e).__name__}: {e}); recomputing")
    log(f"hj_kernel: computing {spec.points} R={spec.radius} a_max={spec.a_max} T={spec.horizon} ...")
    kernel = compute(spec)
    save(kernel, path)
    log(f"hj_kernel: computed in {kernel.run_time_s:.1f} s, saved {path}")
    return kernel


def slice_grid(x_range=SLICE_X, y_range=SLICE_Y, step=SLICE_STEP):
    """Positions of the figure slice: xs, ys (endpoints included, spacing ``step``) and P (Ny, Nx, 2)."""
    nx = int(round((x_range[1] - x_range[0]) / step)) + 1
    ny = int(round((y_range[1] - y_range[0]) / step)) + 1
    xs = x_range[0] + step * np.arange(nx)
    ys = y_range[0] + step * np.arange(ny)
    X, Y = np.meshgrid(xs, ys)  # (Ny, Nx)
    return xs, ys, np.stack([X, Y], axis=-1)


def free_mask(P, radius: float) -> np.ndarray:
    """Positions outside the (closed) unsafe disk: ||p|| > R, i.e. h > 0."""
    return np.linalg.norm(np.asarray(P, float), axis=-1) > radius


def slice_states(P, velocity=SLICE_VELOCITY) -> np.ndarray:
    """States (..., 4) = positions P (..., 2) with the constant velocity (vx, vy)."""
    P = np.asarray(P, float)
    return np.concatenate([P, np.broadcast_to(np.asarray(velocity, float), P.shape)], axis=-1)


def kernel_fraction(kernel: Kernel, velocity=SLICE_VELOCITY, step=SLICE_STEP, x_range=SLICE_X,
                    y_range=SLICE_Y, radius: float | None = None) -> float:
    """Share (0..1) of the free positions (``free_mask``, R = kernel.spec.radius unless given) of the
    slice x_range x y_range (``step`` grid) at ``velocity`` whose state is in the kernel."""
    _, _, P = slice_grid(x_range, y_range, step)
    free = free_mask(P, kernel.spec.radius if radius is None else radius)
    inside = kernel.contains(slice_states(P, velocity))
    return float(np.mean(inside[free]))


# ---------------------------------------------------------------------------------------------------
# grid-refinement study (command line)

def grid_study(points_list, radius: float, *, a_max: float = 0.5, horizon: float = 8.0, tol_pp: float = 0.5,
               lower=KernelSpec.lower, upper=KernelSpec.upper, cache_dir="out/hj_kernel",
               log: Callable = print, on_row: Callable | None = None, min_points: int = 0) -> dict:
    """Solve on n^4 grids for n in ``points_list`` (ascending) and report each one's run time and slice
    kernel fraction; stop refining once the fraction changes by < tol_pp percentage points from the
    previous size (checked only from n >= ``min_points`` on, to confirm a small change with a finer
    grid). Returns {"radius", ..., "rows": [...], "converged": bool}; converged is True when the last
    change (from n >= min_points) is below tol_pp."""
    rows, converged = [], False
    for n in points_list:
        spec = KernelSpec(a_max=a_max, radius=radius, points=(n,) * DIM, lower=tuple(lower),
                          upper=tuple(upper), horizon=horizon)
        k = load_or_compute(spec, cache_dir, log)
        frac = 100.0 * kernel_fraction(k)
        change = None if not rows else frac - rows[-1]["kernel_fraction_pct"]
        rows.append({"points": n, "cell_sizes": [round(c, 6) for c in spec.cell_sizes()],
                     "run_time_s": round(k.run_time_s, 2), "kernel_fraction_pct": round(frac, 3),
                     "change_pp": None if change is None else round(change, 3) + 0.0,  # no "-0.0"
                     "last_max_abs_change": k.convergence.get("last_max_abs_change"),
                     "loadavg_1min_after": k.host.get("loadavg_1min_after"),
                     "key": spec.key()})
        log(f"hj_kernel: R={radius} n={n}: {rows[-1]}")
        if on_row is not None:
            on_row(rows)
        if change is not None and abs(change) < tol_pp and n >= min_points:
            converged = True
            break
    return {"radius": radius, "a_max": a_max, "horizon": horizon, "lower": list(lower), "upper": list(upper),
            "tolerance_pp": tol_pp, "rows": rows, "converged": converged}


def study_markdown(studies: list, note: str = "") -> str:
    lines = ["# HJ viability kernel of the planar double integrator: grid-refinement study", "",
             "Produced by `python -m plcbf_ros.experiments.safe_sets.hj_kernel` "
             "(plcbf_ros/experiments/safe_sets/hj_kernel.py): hj_reachability 0.7, WENO5 + TVD-RK3, float32, "
             "n^4 nodes over the domain below, horizon T, V(x, -T) > 0. "
             "Kernel fraction = share of the free positions (||p|| > R) of the slice p in [-10, 2] x [-4, 4] "
             "(0.25 m grid) at v = (2, 0) m/s that are in the kernel (multilinear interpolation of V). "
             "Change = difference from the previous grid size in percentage points; refinement stops "
             "below the tolerance. Run time = the solve's wall time incl. JIT compile, 2-core VM.", ""]
    if note:
        lines += [note, ""]
    for s in studies:
        lines += [f"## R = {s['radius']} m, a_max = {s['a_max']} m/s^2, T = {s['horizon']} s, "
                  f"domain {s['lower']} .. {s['upper']} (px, py, vx, vy)", "",
                  "| points per axis | cell sizes px, py, vx, vy | run time [s] (load avg after) | kernel fraction [%] | change [pp] | max abs dV over last dT |",
                  "|---|---|---|---|---|---|"]
        for r in s["rows"]:
            ch = "-" if r["change_pp"] is None else f"{r['change_pp']:+.3f}"
            dv, la = r.get("last_max_abs_change"), r.get("loadavg_1min_after")
            load = "" if la is None else f" ({la:.1f})"
            lines.append(f"| {r['points']} | {', '.join(f'{c:.4g}' for c in r['cell_sizes'])} | {r['run_time_s']:.1f}{load} "
                         f"| {r['kernel_fraction_pct']:.3f} | {ch} | {'-' if dv is None else f'{dv:.2e}'} |")
        status = ("in progress" if s.get("in_progress") else
                  "converged" if s["converged"] else "NOT converged (ran out of grid sizes)")
        lines += ["", f"Refinement {status} (tolerance {s['tolerance_pp']} pp).", ""]
    return "\n".join(lines) + "\n"


def _floats(text):
    return tuple(float(t) for t in text.split(","))


def main(argv=None) -> int:
    ap = argparse.ArgumentParser(prog="python -m plcbf_ros.experiments.safe_sets.hj_kernel",
                                 description="Grid-refinement study of the double integrator's HJ viability kernel")
    ap.add_argument("--points", default="31,41,51", help="grid sizes n (n^4 nodes), ascending, comma-separated")
    ap.add_argument("--radius", default="1.5", help="R = obstacle + robot radius [m]; comma-separated for several studies")
    ap.add_argument("--a-max", type=float, default=0.5)
    ap.add_argument("--horizon", type=float, default=8.0)
    ap.add_argument("--lower", default=",".join(str(v) for v in KernelSpec.lower))
    ap.add_argument("--upper", default=",".join(str(v) for v in KernelSpec.upper))
    ap.add_argument("--tol", type=float, default=0.5, help="stop when the fraction changes by less (percentage points)")
    ap.add_argument("--min-points", type=int, default=0,
                    help="apply the stopping rule only from this grid size on (default 0: from the second size)")
    ap.add_argument("--out", default="docs/results", help="folder for hj_grid_study.json / .md")
    ap.add_argument("--cache-dir", default="out/hj_kernel")
    ap.add_argument("--note", default="", help="extra paragraph for the markdown")
    a = ap.parse_args(argv)
    points = [int(p) for p in a.points.split(",")]
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    studies: list = []

    def write(partial_rows=None, radius=None):
        cur = list(studies)
        if partial_rows is not None:
            cur.append({"radius": radius, "a_max": a.a_max, "horizon": a.horizon, "lower": list(_floats(a.lower)),
                        "upper": list(_floats(a.upper)), "tolerance_pp": a.tol, "rows": partial_rows,
                        "converged": False, "in_progress": True})
        (out / "hj_grid_study.json").write_text(json.dumps({"studies": cur}, indent=2) + "\n")
        (out / "hj_grid_study.md").write_text(study_markdown(cur, a.note))

    for r in _floats(a.radius):
        s = grid_study(points, r, a_max=a.a_max, horizon=a.horizon, tol_pp=a.tol, lower=_floats(a.lower),
                       upper=_floats(a.upper), cache_dir=a.cache_dir, log=lambda m: print(m, flush=True),
                       on_row=lambda rows, r=r: write(rows, r), min_points=a.min_points)
        studies.append(s)
        write()
    return 0


if __name__ == "__main__":
    sys.exit(main())
