"""Exact volume of the CBF-admissible input set K_cbf (paper eq. 11) for a box input set.

K_cbf = {u in [lo, hi] : a . u >= b} with a = g(x)^T grad H (m,) and b = -alpha H - grad H . f(x).
Substituting u_i = lo_i + w_i s_i, s ~ U[0, 1]^m, the admissible fraction of the box is
P(sum_i c_i s_i >= t) with c_i = a_i w_i and t = b - a . lo. Negative c_i are flipped
(s_i -> 1 - s_i), and the CDF of a sum of scaled uniforms (inclusion-exclusion over the 2^k
vertices of the box, sometimes called the Barrow-Smith formula) gives, for c_i > 0,

    P(sum c_i s_i <= t) = 1 / (k! prod c_i) * sum_{S subset [k]} (-1)^|S| (t - sum_{i in S} c_i)_+^k.

Coefficients below ``rel_tol`` times the largest are numerically degenerate in that formula
(cancellation ~ eps / c_i); such a dimension is replaced by its mean contribution c_i / 2, which is
second-order accurate in c_i. With rel_tol = 1e-5 (float64) both errors stay near 1e-10.
"""
from __future__ import annotations

import math

import jax.numpy as jnp
import numpy as np


def default_rel_tol(dtype) -> float:
    return 1e-5 if jnp.dtype(dtype) == jnp.float64 else 1e-2


def _subset_table(k: int):
    """All subsets of range(k) as a (2^k, k) 0/1 matrix and their signs (-1)^|S|."""
    rows = np.array([[(s >> i) & 1 for i in range(k)] for s in range(2 ** k)], dtype=np.float64)
    signs = (-1.0) ** rows.sum(axis=1)
    return rows, signs


def _upper_tail(c, t, k: int):
    """P(sum_{i<k} c_i s_i >= t) for c (..., k) > 0 normalised so that max c <= 1."""
    if k == 0:
        return jnp.where(t <= 0.0, 1.0, 0.0)
    rows, signs = _subset_table(k)
    shifts = c @ jnp.asarray(rows.T, dtype=c.dtype)            # (..., 2^k)
    terms = jnp.maximum(t[..., None] - shifts, 0.0) ** k       # (..., 2^k)
    prod_c = jnp.prod(c, axis=-1)
    safe_prod = jnp.where(prod_c > 0, prod_c, 1.0)
    cdf = (terms @ jnp.asarray(signs, dtype=c.dtype)) / (math.factorial(k) * safe_prod)
    total = jnp.sum(c, axis=-1)
    cdf = jnp.where(t <= 0.0, 0.0, jnp.where(t >= total, 1.0, jnp.clip(cdf, 0.0, 1.0)))
    return 1.0 - cdf


def admissible_fraction(a, b, lo, hi, rel_tol: float | None = None):
    """Fraction of the box [lo, hi] where a . u >= b (exact up to ``rel_tol`` handling).

    Args:
      a: (..., m) constraint normals (one row per policy).
      b: (...,) right-hand sides.
      lo, hi: (m,) box bounds, hi >= lo.
    Returns:
      (...,) fraction in [0, 1]; multiply by prod(hi - lo) for the volume.
    """
    a = jnp.asarray(a)
    m = a.shape[-1]
    tol = default_rel_tol(a.dtype) if rel_tol is None else rel_tol
    w = hi - lo
    c = a * w
    t = b - a @ lo
    t = t - jnp.sum(jnp.minimum(c, 0.0), axis=-1)
    c = jnp.abs(c)
    scale = jnp.max(c, axis=-1)
    degenerate = scale <= 1e-300
    safe_scale = jnp.where(degenerate, 1.0, scale)
    c = c / safe_scale[..., None]
    t = jnp.where(degenerate, t, t / safe_scale)
    c_sorted = -jnp.sort(-c, axis=-1)                           # descending
    n_active = jnp.where(degenerate, 0, jnp.sum(c_sorted > tol, axis=-1))
    # Tail sums of the dropped (smallest) coefficients for every possible active count k.
    tails = jnp.flip(jnp.cumsum(jnp.flip(c_sorted, -1), axis=-1), -1)      # tails[..., k] = sum_{i>=k}
    tails = jnp.concatenate([tails, jnp.zeros_like(tails[..., :1])], axis=-1)
    out = jnp.zeros_like(t)
    for k in range(m + 1):
        t_k = t - 0.5 * jnp.where(degenerate, 0.0, tails[..., k])
        p_k = _upper_tail(c_sorted[..., :k], t_k, k)
        out = jnp.where(n_active == k, p_k, out)
    return out


def admissible_volume(a, b, lo, hi, rel_tol: float | None = None):
    """Vol(K_cbf) = prod(hi - lo) * admissible_fraction (paper eq. 11-12)."""
    return jnp.prod(hi - lo) * admissible_fraction(a, b, lo, hi, rel_tol)
