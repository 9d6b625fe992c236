"""volume.admissible_fraction against Monte Carlo and exact independent geometry (m = 1..4: polygon clipping
in 2-D, integrated over u3 and then u4)."""
import zlib

import numpy as np
import pytest
from scipy import integrate

import jax.numpy as jnp

from plcbf_ros.core import volume

N_MC = 400_000
RNG_SEED = 12345


def frac(a, b, lo, hi, **kw):
    return float(volume.admissible_fraction(jnp.asarray(a, float), jnp.asarray(b, float),
                                            jnp.asarray(lo, float), jnp.asarray(hi, float), **kw))


def mc_fraction(a, b, lo, hi, rng, n=N_MC):
    u = rng.uniform(np.asarray(lo, float), np.asarray(hi, float), size=(n, len(lo)))
    p = float(np.mean(u @ np.asarray(a, float) >= b))
    return p, np.sqrt(max(p * (1 - p), 1.0 / n) / n)


# ---------------------------------------------------------------- exact independent formulas
def exact_1d(a, b, lo, hi):
    """Length of {u in [lo, hi] : a u >= b} / (hi - lo)."""
    (a,), (lo,), (hi,) = a, lo, hi
    if a == 0:
        return 1.0 if b <= 0 else 0.0
    if a > 0:
        s, e = max(lo, b / a), hi
    else:
        s, e = lo, min(hi, b / a)
    return max(e - s, 0.0) / (hi - lo)


def clip_polygon(poly, a, b):
    """Sutherland-Hodgman: keep the part of polygon (list of 2-vectors) with a . u >= b."""
    out = []
    k = len(poly)
    for i in range(k):
        p, q = np.asarray(poly[i]), np.asarray(poly[(i + 1) % k])
        sp, sq = a @ p - b, a @ q - b
        if sp >= 0:
            out.append(p)
        if (sp >= 0) != (sq >= 0):
            out.append(p + (q - p) * (sp / (sp - sq)))
    return out


def shoelace(poly):
    if len(poly) < 3:
        return 0.0
    x = np.array([p[0] for p in poly])
    y = np.array([p[1] for p in poly])
    return 0.5 * abs(np.dot(x, np.roll(y, -1)) - np.dot(y, np.roll(x, -1)))


def clipped_area_2d(a, b, lo, hi):
    a = np.asarray(a, float)
    box = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    if not np.any(a):
        return float((hi[0] - lo[0]) * (hi[1] - lo[1])) if b <= 0 else 0.0
    return shoelace(clip_polygon(box, a, b))


def exact_2d(a, b, lo, hi):
    return clipped_area_2d(a, b, lo, hi) / ((hi[0] - lo[0]) * (hi[1] - lo[1]))


def exact_3d(a, b, lo, hi):
    """Integrate the exact 2-D clipped area over u3 (piecewise quadratic, breakpoints given)."""
    a = np.asarray(a, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    pts = []
    if a[2] != 0:
        for v1 in (lo[0], hi[0]):
            for v2 in (lo[1], hi[1]):
                z = (b - a[0] * v1 - a[1] * v2) / a[2]
                if lo[2] < z < hi[2]:
                    pts.append(z)
    val, _ = integrate.quad(lambda z: clipped_area_2d(a[:2], b - a[2] * z, lo[:2], hi[:2]), lo[2], hi[2],
                            points=sorted(pts) or None, epsabs=1e-13, epsrel=1e-13, limit=200)
    return val / np.prod(hi - lo)


def _gauss_legendre_pieces(fn, breaks, lo, hi, nodes=3):
    """Integral of fn over [lo, hi] where fn is a polynomial of degree <= 2 nodes - 1 between the breaks:
    Gauss-Legendre with ``nodes`` points per piece is exact there (up to rounding)."""
    x, w = np.polynomial.legendre.leggauss(nodes)
    edges = np.unique(np.clip(np.concatenate([[lo, hi], breaks]), lo, hi))
    total = 0.0
    for s, e in zip(edges[:-1], edges[1:]):
        if e > s:
            total += 0.5 * (e - s) * sum(wi * fn(0.5 * (s + e) + 0.5 * (e - s) * xi) for xi, wi in zip(x, w))
    return total


def exact_4d(a, b, lo, hi):
    """Integrate the exact 3-D clipped volume over u4: as a function of u4 it is a cubic between the levels
    u4 = (b - a_123 . v) / a4 at which the cut passes a vertex v of the 3-D box, so Gauss-Legendre with
    3 nodes per piece integrates it exactly."""
    a = np.asarray(a, float)
    lo, hi = np.asarray(lo, float), np.asarray(hi, float)
    w3 = np.prod(hi[:3] - lo[:3])
    vol3 = lambda z: w3 * exact_3d(a[:3], b - a[3] * z, lo[:3], hi[:3])  # noqa: E731
    if a[3] == 0:
        return vol3(lo[3]) / w3
    verts = np.array(np.meshgrid(*[(lo[i], hi[i]) for i in range(3)], indexing="ij")).reshape(3, -1).T
    breaks = (b - verts @ a[:3]) / a[3]
    return _gauss_legendre_pieces(vol3, breaks, lo[3], hi[3]) / np.prod(hi - lo)


def test_exact_4d_reference_on_known_values():
    """The m = 4 reference itself: the unit cube cut u1 + u2 + u3 + u4 >= t has the Irwin-Hall tail
    1 - t^4 / 24 for t <= 1 and 1/2 at t = 2 (symmetry); a cut along one axis is its 1-D length."""
    one, zero = np.ones(4), np.zeros(4)
    for t in (0.3, 0.7, 1.0):
        assert abs(exact_4d(one, t, zero, one) - (1 - t ** 4 / 24)) <= 1e-13
    assert abs(exact_4d(one, 2.0, zero, one) - 0.5) <= 1e-13
    assert abs(exact_4d([0.0, 0.0, 0.0, 2.0], 0.5, zero, one) - 0.75) <= 1e-13
    assert abs(exact_4d([0.0, 3.0, 0.0, 0.0], 0.5, zero, one) - 5 / 6) <= 1e-13


# ---------------------------------------------------------------- cases
def random_case(rng, m):
    lo = rng.uniform(-2.0, 0.5, m)
    hi = lo + rng.uniform(0.1, 3.0, m)          # unequal widths
    a = rng.normal(size=m)
    u = rng.uniform(lo, hi)
    return a, float(a @ u), lo, hi


def special_cases():
    """(label, a, b, lo, hi) with the corner cases of the brief."""
    lo3, hi3 = np.array([-1.0, -0.2, 0.5]), np.array([2.0, 0.3, 3.0])
    lo2, hi2 = np.array([-0.5, -2.0]), np.array([1.5, 0.25])
    lo4, hi4 = np.array([-1.0, -0.5, 0.0, -3.0]), np.array([0.5, 1.5, 0.1, 1.0])
    cases = [
        ("zero_a_b_pos", [0.0, 0.0, 0.0], 0.3, lo3, hi3),
        ("zero_a_b_neg", [0.0, 0.0, 0.0], -0.3, lo3, hi3),
        ("zero_a_b_zero", [0.0, 0.0], 0.0, lo2, hi2),
        ("zero_a_1d_empty", [0.0], 1e-3, [-1.0], [2.0]),
        ("one_zero_coef", [1.3, 0.0, -0.4], 0.2, lo3, hi3),
        ("tiny_coef_3d", [1.0, 1e-9, -0.7], 0.1, lo3, hi3),
        ("tiny_coef_2d", [1e-9, -0.8], 0.3, lo2, hi2),
        ("tiny_coef_4d", [0.5, -1.2, 1e-9 * 0.5, 0.9], -0.2, lo4, hi4),
        ("small_coef_4d", [0.5, -1.2, 0.03, 0.9], -0.2, lo4, hi4),      # c_3 / max c = 8e-4: above rel_tol
        ("near_tol_below_2d", [3e-6, 1.0], -0.5, lo2, hi2),
        ("near_tol_above_2d", [3e-5, 1.0], -0.5, lo2, hi2),
        ("all_negative_3d", [-0.3, -1.1, -0.6], -1.0, lo3, hi3),
        ("all_negative_4d", [-0.3, -1.1, -0.6, -0.2], -0.5, lo4, hi4),
        ("mixed_4d", [0.9, -0.4, 2.0, 0.3], 0.1, lo4, hi4),
        ("huge_scale_2d", [3e4, -1e4], 2e3, lo2, hi2),
        ("small_scale_2d", [3e-7, -1e-7], 1e-8, lo2, hi2),
    ]
    # empty cut (b above max) and full cut (b below min) for m = 1..4
    for lo, hi, a in (([-1.0], [2.0], [0.7]), (lo2, hi2, [1.0, -2.0]), (lo3, hi3, [0.5, -1.0, 0.25]),
                      (lo4, hi4, [-0.3, 1.0, 0.7, -0.1])):
        a = np.asarray(a)
        lo, hi = np.asarray(lo), np.asarray(hi)
        amax = float(np.sum(np.where(a > 0, a * hi, a * lo)))
        amin = float(np.sum(np.where(a > 0, a * lo, a * hi)))
        cases.append((f"empty_m{len(a)}", a, amax + 1e-6, lo, hi))
        cases.append((f"full_m{len(a)}", a, amin - 1e-6, lo, hi))
    return cases


def _all_cases():
    rng = np.random.default_rng(RNG_SEED)
    cases = [(f"random_m{m}_{i}",) + random_case(rng, m) for m in (1, 2, 3, 4) for i in range(6)]
    return cases + special_cases()


ALL_CASES = _all_cases()


@pytest.mark.parametrize("label,a,b,lo,hi", ALL_CASES, ids=[c[0] for c in ALL_CASES])
def test_fraction_matches_monte_carlo(label, a, b, lo, hi):
    rng = np.random.default_rng(zlib.crc32(label.encode()))
    got = frac(a, b, lo, hi)
    p, se = mc_fraction(a, b, lo, hi, rng)
    assert 0.0 <= got <= 1.0
    assert abs(got - p) <= 5 * se + 1e-3, (label, got, p, se)


@pytest.mark.parametrize("label,a,b,lo,hi", ALL_CASES, ids=[c[0] for c in ALL_CASES])
def test_fraction_matches_exact_geometry(label, a, b, lo, hi):
    m = len(a)
    ref = {1: exact_1d, 2: exact_2d, 3: exact_3d, 4: exact_4d}[m](np.asarray(a, float), b, np.asarray(lo, float),
                                                       np.asarray(hi, float))
    got = frac(a, b, lo, hi)
    assert abs(got - ref) <= 1e-9, (label, got, ref)


def test_exact_values_of_special_cuts():
    lo3, hi3 = [-1.0, -0.2, 0.5], [2.0, 0.3, 3.0]
    assert frac([0, 0, 0], 0.3, lo3, hi3) == 0.0
    assert frac([0, 0, 0], -0.3, lo3, hi3) == 1.0
    assert frac([0, 0, 0], 0.0, lo3, hi3) == 1.0          # 0 >= 0 holds everywhere
    for label, a, b, lo, hi in special_cases():
        if label.startswith("empty_"):
            assert frac(a, b, lo, hi) == 0.0, label
        if label.startswith("full_"):
            assert frac(a, b, lo, hi) == 1.0, label
    # half of a symmetric box by symmetry, for every m
    for m in (1, 2, 3, 4):
        a = np.linspace(-1.0, 2.0, m) + 0.1
        assert abs(frac(a, 0.0, -np.ones(m), np.ones(m)) - 0.5) <= 1e-12


@pytest.mark.parametrize("m", [1, 2, 3, 4])
def test_batch_matches_row_by_row(m):
    rng = np.random.default_rng(7 + m)
    lo = rng.uniform(-2.0, 0.0, m)
    hi = lo + rng.uniform(0.2, 2.5, m)
    rows = [random_case(rng, m)[:2] for _ in range(12)]
    a0 = rng.normal(size=m)
    rows += [(np.zeros(m), 0.5), (np.zeros(m), -0.5), (a0 * np.where(np.arange(m) == 0, 1e-9, 1.0), 0.1),
             (-np.abs(a0), -0.2), (a0, 1e6), (a0, -1e6)]
    A = np.stack([r[0] for r in rows])
    B = np.array([r[1] for r in rows])
    batch = np.asarray(volume.admissible_fraction(jnp.asarray(A), jnp.asarray(B), jnp.asarray(lo), jnp.asarray(hi)))
    assert batch.shape == (len(rows),)
    single = np.array([frac(A[i], B[i], lo, hi) for i in range(len(rows))])
    np.testing.assert_allclose(batch, single, rtol=0, atol=1e-13)
    # and the volume is the box volume times the fraction
    vol = np.asarray(volume.admissible_volume(jnp.asarray(A), jnp.asarray(B), jnp.asarray(lo), jnp.asarray(hi)))
    np.testing.assert_allclose(vol, np.prod(hi - lo) * batch, rtol=1e-14, atol=0)
