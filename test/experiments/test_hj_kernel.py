"""HJ viability kernel of the planar double integrator (plcbf_ros/experiments/safe_sets/hj_kernel.py).

The kernel of the analytic tests is the 21^4 grid over a small domain solved over 6 s, read from
test/data/hj_kernel_21.npz (``hk.load``, which checks it against the spec); what ties the file to the
code is the fresh solve of the first half second on the same grid (``fresh_first``, every run), which
must reproduce the values and the convergence record committed with it (hj_reference_data.py writes
both files). Analytic labels come from independent NumPy formulas of the per-axis braking trajectory and
of a provable collision bound, each with a margin of two grid cells.
"""
import re
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.experiments.safe_sets import hj_kernel as hk

sys.path.insert(0, str(Path(__file__).resolve().parent))
import hj_reference_data as REF  # noqa: E402

A_MAX = 0.5
R = 1.5
SPEC = REF.SPEC                          # points (21,)*4 over (-5, -3, -2.5, -2.5) .. (3, 3, 2.5, 2.5), T = 6 s
assert (SPEC.a_max, SPEC.radius, SPEC.horizon, SPEC.time_samples) == (A_MAX, R, 6.0, 7)
CELL = np.array(SPEC.cell_sizes())       # 0.4, 0.3, 0.25, 0.25
MARGIN_X, MARGIN_Y = 2 * CELL[0], 2 * CELL[1]  # two position cells [m]
MARGIN_P = max(MARGIN_X, MARGIN_Y)
LO, HI = np.array(SPEC.lower), np.array(SPEC.upper)


COMPUTE_WALL_S = {}      # what this module saw compute() take


@pytest.fixture(scope="module")
def kernel():
    """The committed 6 s kernel (test/data/hj_kernel_21.npz), checked against SPEC by hk.load."""
    return hk.load(REF.KERNEL_FILE, SPEC)


@pytest.fixture(scope="module")
def fresh_first():
    """A fresh solve of the same grid over the first half second (REF.FIRST_SPEC)."""
    t0 = time.perf_counter()
    k = hk.compute(REF.FIRST_SPEC)
    COMPUTE_WALL_S["fresh_first"] = time.perf_counter() - t0
    return k


# --- independent analytic formulas ------------------------------------------------------------------

def braking_clearance(states, a=A_MAX, r=R, samples=401):
    """min over the per-axis full-braking trajectory (u_i = -a sign(v_i) until v_i = 0) of ||p|| - r,
    and the stopping point. Trajectory sampled densely in time (dt <= 5/400 s, i.e. <= 3 cm of travel)."""
    s = np.atleast_2d(states)
    p, v = s[:, :2], s[:, 2:]
    t_stop = np.abs(v) / a                                        # (N, 2)
    t = np.linspace(0.0, 1.0, samples)[None, :, None] * t_stop.max(axis=1)[:, None, None]
    tau = np.minimum(t, t_stop[:, None, :])                       # (N, T, 2)
    traj = p[:, None, :] + v[:, None, :] * tau - 0.5 * a * np.sign(v)[:, None, :] * tau ** 2
    stop = p + v * np.abs(v) / (2 * a)                            # p + sign(v) v^2 / (2a)
    return np.linalg.norm(traj, axis=-1).min(axis=1) - r, stop


def provably_unsafe_head_on(states, a=A_MAX, r=R, mx=MARGIN_X, my=MARGIN_Y, n_c=400):
    """Provable collision of a robot at px < 0 moving in +x (vx > 0), with margins. Whatever the input,
    x(t) >= px + vx t - a t^2 / 2 (full braking is the slowest approach), so x reaches -c (0 < c < r)
    no later than the braking time t_L(c) whenever the stopping distance vx^2 / 2a exceeds the gap
    -c - px (here: by at least ``mx``); by then the best swerve has moved the robot laterally by at
    most |py| + |vy| t_L + a t_L^2 / 2 (per-axis input bound), which must fall short of the disk's
    half-chord sqrt(r^2 - c^2) (here: by at least ``my``) for some c: then the robot is inside the
    disk at that moment, whatever it does."""
    s = np.atleast_2d(states)
    px, py, vx, vy = s.T
    c = np.linspace(0.0, r, n_c + 2)[1:-1][None, :]
    gap = -c - px[:, None]
    reach = (vx[:, None] > 0) & (gap > 0) & (vx[:, None] ** 2 / (2 * a) >= gap + mx)
    t_l = (vx[:, None] - np.sqrt(np.maximum(vx[:, None] ** 2 - 2 * a * gap, 0.0))) / a
    lateral = np.abs(py)[:, None] + np.abs(vy)[:, None] * t_l + 0.5 * a * t_l ** 2
    return np.any(reach & (lateral <= np.sqrt(r ** 2 - c ** 2) - my), axis=1)


def interior(states, cells=2):
    """At least ``cells`` grid cells away from every face of the grid box."""
    return np.all((states >= LO + cells * CELL) & (states <= HI - cells * CELL), axis=-1)


def surely_viable(states):
    """Braking clears the disk by two position cells and stops two cells inside the grid."""
    clear, stop = braking_clearance(states)
    stop_in = np.all((stop >= LO[:2] + 2 * CELL[:2]) & (stop <= HI[:2] - 2 * CELL[:2]), axis=-1)
    return (clear > MARGIN_P) & stop_in & interior(states)


def surely_unsafe(states):
    """Provably enters the disk, with two-cell margins in the gap and in the swerve."""
    return provably_unsafe_head_on(states) & interior(states)


def random_states(n, seed):
    rng = np.random.default_rng(seed)
    return LO + (HI - LO) * rng.random((n, 4))


# --- (a) analytic facts ---------------------------------------------------------------------------

def test_solve_runs_float32_under_global_x64(fresh_first, kernel):
    import jax
    assert jax.config.jax_enable_x64  # test/conftest.py enables x64 for the whole suite
    spec = REF.FIRST_SPEC
    assert fresh_first.values.dtype == np.float32 and fresh_first.values.shape == spec.points
    assert 0 < fresh_first.run_time_s <= COMPUTE_WALL_S["fresh_first"]   # seconds of this solve, inside compute()
    assert len(fresh_first.convergence["max_abs_change"]) == spec.time_samples - 1
    # the committed 6 s solve: V changes a lot early on (the backward tube grows), nothing over the last second
    conv = kernel.convergence
    assert kernel.values.dtype == np.float32 and len(conv["max_abs_change"]) == SPEC.time_samples - 1
    assert conv["max_abs_change"][0] > 0.5 and conv["last_max_abs_change"] < 1e-2


def test_fresh_solve_reproduces_the_committed_first_half_second(fresh_first, kernel):
    """This checkout's solver gives the values and the convergence record that the committed files were
    written with (same grid, first 0.5 s): the committed 6 s kernel is what compute() gives here."""
    values, conv = REF.load_first()
    got = fresh_first.values[REF.sample_index()]
    assert (values > 0).any() and (values < 0).any()      # nodes on both sides of the zero level
    np.testing.assert_allclose(got, values, rtol=0, atol=1e-4)
    np.testing.assert_allclose(fresh_first.convergence["max_abs_change"], conv["max_abs_change"], rtol=0, atol=1e-4)
    np.testing.assert_allclose(fresh_first.convergence["node_fraction"], conv["node_fraction"], rtol=0, atol=1e-4)
    assert fresh_first.convergence["times"] == conv["times"] == [0.0, -0.25, -0.5]
    # the half-second tube contains the 6 s kernel (V is non-increasing in T) and both start from V(0) = h
    assert np.all(kernel.values <= fresh_first.values + 1e-3)     # (up to 1.2e-4 above it inside the disk)
    assert kernel.convergence["node_fraction"][0] == conv["node_fraction"][0]


def test_hand_picked_states(kernel):
    # rest and slow motion far from the disk; passing beside it; moving away behind it; braking in
    # time (1.3 m/s from 4.1 m: stops 2.4 m from the centre)
    viable = np.array([[-4.0, 0.0, 0.0, 0.0], [-4.0, 0.0, 1.0, 0.0], [-3.0, 2.2, 1.2, 0.0],
                       [2.0, 1.5, 0.4, 0.0], [-4.1, 0.0, 1.3, 0.0]])
    assert surely_viable(viable).all()
    assert kernel.contains(viable).all(), kernel.value_at(viable)
    # straight at the centre from 2.6 m (gap 1.1 m) at 2 m/s (braking needs 4 m) and from 3 m (gap
    # 1.5 m) at 1.8 m/s (braking needs 3.24 m): the best swerve cannot clear
    doomed = np.array([[-2.6, 0.0, 2.0, 0.0], [-3.0, 0.0, 1.8, 0.0]])
    clear, _ = braking_clearance(doomed)
    assert (clear < 0).all() and surely_unsafe(doomed).all()
    assert not kernel.contains(doomed).any(), kernel.value_at(doomed)


def test_braking_clears_disk_implies_in_kernel(kernel):
    x = random_states(6000, seed=1)
    lab = surely_viable(x)
    assert lab.sum() > 200
    inside = kernel.contains(x[lab])
    assert inside.all(), x[lab][~inside][:5]


def test_provable_collision_implies_not_in_kernel(kernel):
    rng = np.random.default_rng(2)
    # sample near the head-on line so that enough states carry the label
    n = 6000
    x = np.column_stack([rng.uniform(-4.2, -1.6, n), rng.uniform(-0.6, 0.6, n),
                         rng.uniform(0.5, 2.0, n), rng.uniform(-0.3, 0.3, n)])
    lab = surely_unsafe(x)
    assert lab.sum() > 300
    assert not surely_viable(x[lab]).any()  # the two labels are disjoint
    hit = kernel.contains(x[lab])
    assert not hit.any(), x[lab][hit][:5]


def test_states_in_disk_not_in_kernel(kernel):
    rng = np.random.default_rng(3)
    n = 2000
    rad = (R - MARGIN_P) * np.sqrt(rng.random(n))
    ang = rng.uniform(0, 2 * np.pi, n)
    x = np.column_stack([rad * np.cos(ang), rad * np.sin(ang), rng.uniform(-2.0, 2.0, (n, 2))])
    assert not kernel.contains(x).any()
    # and at the grid nodes V(-T) <= h (V is a minimum over time of h along the best trajectory)
    ax = kernel.axes
    h = np.hypot(ax[0][:, None], ax[1][None, :]) - R
    assert np.all(kernel.values <= h[:, :, None, None] + 1e-3)


def test_kernel_fraction_is_plausible(kernel):
    # a kernel strictly between empty and the free set on the slice
    f = hk.kernel_fraction(kernel, x_range=(-4.0, 2.0), y_range=(-3.0, 3.0), velocity=(1.0, 0.0))
    assert 0.5 < f < 1.0
    # at rest every position a cell or two off the disk is viable
    assert hk.kernel_fraction(kernel, x_range=(-4.0, 2.0), y_range=(-2.5, 2.5), velocity=(0.0, 0.0),
                              radius=R + MARGIN_P) == 1.0


# --- (b) interpolation ----------------------------------------------------------------------------

SYN_SPEC = hk.KernelSpec(points=(5, 6, 7, 8), lower=(-3.0, -2.0, -1.0, -1.0), upper=(2.0, 2.5, 1.0, 1.5))


def _multilinear(s):
    px, py, vx, vy = np.moveaxis(np.asarray(s, float), -1, 0)
    return 0.3 - 1.2 * px + 0.7 * py * vx - 0.4 * px * py * vx * vy + 0.9 * vy


def _synthetic(fn=_multilinear):
    axes = SYN_SPEC.axes()
    nodes = np.stack(np.meshgrid(*axes, indexing="ij"), axis=-1)
    return hk.Kernel(values=fn(nodes), axes=axes, spec=SYN_SPEC)


def test_interpolation_exact_for_multilinear():
    k = _synthetic()
    rng = np.random.default_rng(4)
    x = np.array(SYN_SPEC.lower) + (np.array(SYN_SPEC.upper) - np.array(SYN_SPEC.lower)) * rng.random((3, 50, 4))
    np.testing.assert_allclose(k.value_at(x), _multilinear(x), rtol=0, atol=1e-12)
    assert k.value_at(x).shape == (3, 50)
    # a quadratic is not reproduced between nodes (the test can tell interpolation schemes apart)
    kq = _synthetic(lambda s: s[..., 0] ** 2)
    assert np.max(np.abs(kq.value_at(x) - x[..., 0] ** 2)) > 1e-2


def test_interpolation_at_nodes_and_outside(kernel):
    k = _synthetic()
    nodes = np.stack(np.meshgrid(*k.axes, indexing="ij"), axis=-1)
    np.testing.assert_allclose(k.value_at(nodes), k.values, rtol=0, atol=1e-12)  # incl. the upper faces
    rng = np.random.default_rng(5)
    idx = tuple(rng.integers(0, n, 200) for n in SPEC.points)
    states = np.stack([kernel.axes[d][idx[d]] for d in range(4)], axis=-1)
    np.testing.assert_allclose(kernel.value_at(states), kernel.values[idx], rtol=0, atol=1e-6)
    out = np.array([[SYN_SPEC.upper[0] + 0.01, 0, 0, 0], [0, SYN_SPEC.lower[1] - 1.0, 0, 0],
                    [0, 0, 0, 2.0], [np.nan, 0, 0, 0]])
    assert np.isnan(k.value_at(out)).all()
    assert not k.contains(out).any()
    with pytest.raises(ValueError, match="states"):
        k.value_at(np.zeros((3, 3)))


# --- (c) cache ------------------------------------------------------------------------------------

def test_cache_round_trip_and_corruption(kernel, tmp_path, monkeypatch):
    calls = []

    def fake_compute(spec):
        calls.append(spec)
        assert spec == SPEC
        return kernel

    monkeypatch.setattr(hk, "compute", fake_compute)
    logs = []
    k1 = hk.load_or_compute(SPEC, tmp_path, log=logs.append)
    path = hk.cache_path(SPEC, tmp_path)
    assert len(calls) == 1 and path.exists() and path.name == f"{SPEC.key()}.npz"

    k2 = hk.load_or_compute(SPEC, tmp_path, log=logs.append)
    assert len(calls) == 1 and "loaded" in logs[-1]
    assert k2 is not k1 and k2.values.dtype == np.float32
    np.testing.assert_array_equal(k2.values, kernel.values)
    for a, b in zip(k2.axes, kernel.axes):
        np.testing.assert_array_equal(a, b)
    assert k2.spec == SPEC and k2.run_time_s == kernel.run_time_s
    assert k2.convergence == kernel.convergence and k2.host == kernel.host and k2.host["cpus"] >= 1

    for corrupt in (b"not an npz file", path.read_bytes()[: path.stat().st_size // 2]):
        path.write_bytes(corrupt)
        n = len(calls)
        k3 = hk.load_or_compute(SPEC, tmp_path, log=logs.append)
        assert len(calls) == n + 1 and any("rejected" in m for m in logs[-3:])
        np.testing.assert_array_equal(k3.values, kernel.values)
        hk.load(path, SPEC)  # rewritten and intact

    # a file of another spec under this spec's name is not trusted
    other = hk.KernelSpec(a_max=A_MAX, radius=1.2, points=SPEC.points, lower=SPEC.lower, upper=SPEC.upper,
                          horizon=SPEC.horizon, time_samples=SPEC.time_samples)
    hk.save(hk.Kernel(values=kernel.values, axes=kernel.axes, spec=other), path)
    n = len(calls)
    hk.load_or_compute(SPEC, tmp_path, log=logs.append)
    assert len(calls) == n + 1
    # ... nor values with a wrong shape
    bad = hk.Kernel(values=kernel.values[:-1], axes=(kernel.axes[0][:-1],) + kernel.axes[1:], spec=SPEC)
    hk.save(bad, path)
    with pytest.raises(ValueError):
        hk.load(path, SPEC)


# --- (d) spec -------------------------------------------------------------------------------------

@pytest.mark.parametrize("kwargs, field", [
    ({"a_max": 0.0}, "a_max"), ({"a_max": float("nan")}, "a_max"), ({"radius": -1.0}, "radius"),
    ({"radius": "big"}, "radius"), ({"points": (41, 41, 41)}, "points"), ({"points": (41, 41, 41, 3)}, "points"),
    ({"points": (41, 41, 41.5, 41)}, "points"), ({"lower": (-14, -7, -3)}, "lower"),
    ({"lower": (1.0, -7, -3, -3)}, "lower"), ({"upper": (6, 7, 3, -0.5)}, "upper"),
    ({"radius": 7.5}, "radius"), ({"horizon": 0.0}, "horizon"), ({"time_samples": 1}, "time_samples"),
    ({"time_samples": 4.0}, "time_samples"),
])
def test_spec_validation_names_field(kwargs, field):
    with pytest.raises(ValueError, match=re.escape(field)):
        hk.KernelSpec(**kwargs)


def test_spec_key_stable():
    a = hk.KernelSpec()
    b = hk.KernelSpec(a_max=0.5, radius=1.5, points=[41, 41, 41, 41], lower=(-14, -7, -3, -3),
                      upper=np.array([6.0, 7.0, 3.0, 3.0]), horizon=8, time_samples=9)
    assert a == b and a.key() == b.key() and re.fullmatch(r"[0-9a-f]{16}", a.key())
    assert isinstance(b.points, tuple) and isinstance(b.upper[0], float)
    keys = {a.key(), hk.KernelSpec(radius=1.55).key(), hk.KernelSpec(a_max=0.6).key(),
            hk.KernelSpec(points=(41, 41, 41, 51)).key(), hk.KernelSpec(horizon=6.0).key(),
            hk.KernelSpec(time_samples=5).key(), hk.KernelSpec(lower=(-14, -7, -3, -3.5)).key()}
    assert len(keys) == 7


def test_slice_helpers():
    xs, ys, P = hk.slice_grid()
    assert xs.shape == (49,) and ys.shape == (33,) and P.shape == (33, 49, 2)
    assert xs[0] == -10.0 and xs[-1] == 2.0 and ys[0] == -4.0 and ys[-1] == 4.0
    np.testing.assert_array_equal(P[3, 5], [xs[5], ys[3]])
    free = hk.free_mask(P, 1.5)
    # the 0.25 m lattice points with ||p|| <= 1.5 (counted independently)
    n_disk = sum(1 for i in range(-6, 7) for j in range(-6, 7) if (0.25 * i) ** 2 + (0.25 * j) ** 2 <= 2.25)
    assert free.size - free.sum() == n_disk


def test_grid_study_stopping_rule(monkeypatch):
    fractions = {21: 0.90, 31: 0.93, 41: 0.934, 51: 0.9342}
    seen = []

    def fake_load_or_compute(spec, cache_dir, log):
        seen.append(spec.points[0])
        return hk.Kernel(values=np.zeros(spec.points, np.float32), axes=spec.axes(), spec=spec, run_time_s=1.0,
                         convergence={"last_max_abs_change": 0.0})

    monkeypatch.setattr(hk, "load_or_compute", fake_load_or_compute)
    monkeypatch.setattr(hk, "kernel_fraction", lambda k: fractions[k.spec.points[0]])
    s = hk.grid_study([21, 31, 41, 51], radius=1.5, log=lambda m: None)
    assert seen == [21, 31, 41] and s["converged"]          # 3.0 pp, then 0.4 pp < 0.5 pp: stop
    assert [r["change_pp"] for r in s["rows"]] == [None, 3.0, 0.4]
    seen.clear()
    s = hk.grid_study([21, 31, 41, 51], radius=1.5, log=lambda m: None, min_points=51)
    assert seen == [21, 31, 41, 51] and s["converged"]
    seen.clear()
    s = hk.grid_study([21, 31], radius=1.5, log=lambda m: None)
    assert not s["converged"]
    md = hk.study_markdown([s])
    assert "| 31 | 0.6667, 0.4667, 0.2, 0.2 | 1.0 | 93.000 | +3.000 |" in md and "NOT converged" in md


def test_interpolation_matches_hj_reachability(kernel):
    """value_at against hj_reachability's own Grid.interpolate (also multilinear) off the nodes."""
    import jax
    import jax.numpy as jnp
    import hj_reachability as hj
    grid = hj.Grid.from_lattice_parameters_and_boundary_conditions(
        hj.sets.Box(jnp.array(SPEC.lower), jnp.array(SPEC.upper)), SPEC.points)
    x = random_states(300, seed=6)
    ref = np.asarray(jax.vmap(lambda s: grid.interpolate(jnp.asarray(kernel.values), s))(jnp.asarray(x)))
    np.testing.assert_allclose(kernel.value_at(x), ref, rtol=0, atol=1e-5)
