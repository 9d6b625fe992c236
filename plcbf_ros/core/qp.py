"""The CBF-QP of paper eq. 13 for a box input set and one half-space:

    u* = argmin ||u - u_nom||^2  s.t.  lo <= u <= hi,  a . u >= b.

Closed form (a continuous quadratic knapsack): by KKT, u(lam) = clip(u_nom + lam a, lo, hi) with
lam >= 0, and phi(lam) = a . u(lam) is piecewise linear and non-decreasing. If phi(0) >= b the
answer is clip(u_nom); otherwise lam* solves phi(lam*) = b, found exactly by evaluating phi at the
2m breakpoints where a coordinate enters or leaves its bounds and interpolating on the segment that
crosses b. The problem is infeasible iff max_{u in box} a . u < b.

Alternative backends (outside jit): ``qpsolvers`` with any installed solver, and a persistent
OSQP object that is set up once and only updated each step.
"""
from __future__ import annotations

import jax.numpy as jnp
import numpy as np


def feasibility_margin(a, b, lo, hi):
    """max_{u in box} a . u - b (>= 0 iff the QP is feasible)."""
    return jnp.sum(jnp.where(a > 0, a * hi, a * lo), axis=-1) - b


def solve_box_halfspace(u_nom, a, b, lo, hi):
    """Exact solution of eq. 13 (jit-friendly).

    Args:
      u_nom, a: (m,); b: (); lo, hi: (m,).
    Returns:
      (u (m,), feasible ()). When infeasible, u maximises a . u over the box (closest to feasible).
    """
    scale = 1.0 + jnp.abs(b) + jnp.sum(jnp.abs(a) * jnp.maximum(jnp.abs(lo), jnp.abs(hi)))
    feasible = feasibility_margin(a, b, lo, hi) >= -1e-12 * scale
    nz = a != 0
    safe_a = jnp.where(nz, a, 1.0)
    enter = jnp.where(nz, (lo - u_nom) / safe_a, 0.0)
    leave = jnp.where(nz, (hi - u_nom) / safe_a, 0.0)
    lam = jnp.sort(jnp.maximum(jnp.concatenate([jnp.zeros(1, a.dtype), enter, leave]), 0.0))
    u_at = jnp.clip(u_nom[None, :] + lam[:, None] * a[None, :], lo, hi)
    phi = u_at @ a                                              # non-decreasing in lam
    reached = phi >= b
    j = jnp.where(jnp.any(reached), jnp.argmax(reached), lam.shape[0] - 1)
    j_prev = jnp.maximum(j - 1, 0)
    dphi = phi[j] - phi[j_prev]
    frac = jnp.where(dphi > 0, (b - phi[j_prev]) / jnp.where(dphi > 0, dphi, 1.0), 1.0)
    lam_star = lam[j_prev] + jnp.clip(frac, 0.0, 1.0) * (lam[j] - lam[j_prev])
    lam_star = jnp.where(reached[0], 0.0, lam_star)
    u = jnp.clip(u_nom + lam_star * a, lo, hi)
    u_best = jnp.where(a > 0, hi, jnp.where(a < 0, lo, jnp.clip(u_nom, lo, hi)))
    return jnp.where(feasible, u, u_best), feasible


def solve_qpsolvers(u_nom, a, b, lo, hi, solver: str = "osqp"):
    """Same QP through ``qpsolvers.solve_qp`` (NumPy in, NumPy out; None when infeasible/failed)."""
    import qpsolvers

    m = len(u_nom)
    kwargs = {}
    if solver == "osqp":
        kwargs = dict(eps_abs=1e-9, eps_rel=1e-9, polishing=True, max_iter=20000)
    sol = qpsolvers.solve_qp(np.eye(m), -np.asarray(u_nom, float), G=-np.asarray(a, float)[None, :],
                             h=np.array([-float(b)]), lb=np.asarray(lo, float), ub=np.asarray(hi, float),
                             solver=solver, **kwargs)
    return None if sol is None else np.asarray(sol, float)


class PersistentOSQP:
    """OSQP set up once for an m-input box + one half-space; each solve only updates the data.

    Constraint matrix A = [I; a^T] with a fixed dense sparsity pattern, so ``update(Ax=...)``
    never triggers a new factorisation structure (avoids qpsolvers' per-call setup, ~0.5 ms).
    Warm starting is off: consecutive filter QPs can differ a lot, and a stale warm start once
    made OSQP hit its iteration limit on a barely feasible problem (reported as infeasible).
    """

    def __init__(self, m: int, eps: float = 1e-9):
        import osqp
        import scipy.sparse as sp

        self.m = m
        rows = np.concatenate([[j, m] for j in range(m)])
        cols = np.repeat(np.arange(m), 2)
        A = sp.csc_matrix((np.ones(2 * m), (rows, cols)), shape=(m + 1, m))
        self._solver = osqp.OSQP()
        self._solver.setup(P=sp.csc_matrix(np.eye(m)), q=np.zeros(m), A=A,
                           l=np.concatenate([-np.ones(m), [-np.inf]]), u=np.concatenate([np.ones(m), [np.inf]]),
                           eps_abs=eps, eps_rel=eps, polishing=True, verbose=False, max_iter=20000,
                           warm_starting=False)

    def solve(self, u_nom, a, b, lo, hi):
        """Returns u (m,) or None when OSQP reports the problem infeasible or unsolved."""
        m = self.m
        Ax = np.empty(2 * m)
        Ax[0::2] = 1.0
        Ax[1::2] = a
        self._solver.update(q=-np.asarray(u_nom, float), Ax=Ax,
                            l=np.concatenate([lo, [b]]), u=np.concatenate([hi, [np.inf]]))
        res = self._solver.solve()
        status = str(getattr(res.info, "status", "")).lower()
        if "infeasible" in status or "solved" not in status or res.x is None:
            return None
        return np.asarray(res.x, float)
