"""qp.solve_box_halfspace (closed form) against qpsolvers (OSQP, DAQP) and qp.PersistentOSQP."""
import warnings
from collections import Counter

import jax
import jax.numpy as jnp
import numpy as np
import pytest
import qpsolvers

from plcbf_ros.core import qp

N_PER_M = 300
ACTIVE_SET = next(s for s in ("daqp", "quadprog") if s in qpsolvers.available_solvers)

_solve_cf = jax.jit(qp.solve_box_halfspace)


def closed_form(u_nom, a, b, lo, hi):
    u, ok = _solve_cf(jnp.asarray(u_nom), jnp.asarray(a), jnp.asarray(float(b)), jnp.asarray(lo), jnp.asarray(hi))
    return np.asarray(u), bool(ok)


def box_max(a, lo, hi):
    return float(np.sum(np.where(a > 0, a * hi, a * lo)))


def reference(u_nom, a, b, lo, hi, solver):
    m = len(u_nom)
    # Normalise the half-space (same feasible set): solver tolerances are absolute, and a badly
    # scaled row (|a| ~ 1e-4) would otherwise be accepted with a violation of ~1e-6.
    na = float(np.linalg.norm(a))
    if na > 0:
        a, b = a / na, b / na
    kw = dict(eps_abs=1e-10, eps_rel=1e-10, polishing=True, max_iter=200000) if solver == "osqp" else {}
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        try:
            sol = qpsolvers.solve_qp(np.eye(m), -u_nom, G=-a[None, :], h=np.array([-b]), lb=lo, ub=hi,
                                     solver=solver, **kw)
        except Exception:  # some solvers raise on infeasible problems
            sol = None
    return None if sol is None or not np.all(np.isfinite(sol)) else np.asarray(sol)


def make_problems(seed=2024):
    """>= 1000 problems: m = 1..4, u_nom in/out of the box, a with zeros, feasible and infeasible."""
    rng = np.random.default_rng(seed)
    probs = []
    for m in (1, 2, 3, 4):
        for i in range(N_PER_M):
            lo = rng.uniform(-2.0, 0.5, m)
            hi = lo + rng.uniform(0.05, 3.0, m)
            a = rng.normal(size=m) * rng.choice([1e-2, 1.0, 30.0])
            a[rng.uniform(size=m) < 0.25] = 0.0
            if i % 2 == 0:
                u_nom = rng.uniform(lo, hi)                                      # inside
            else:
                u_nom = rng.uniform(lo - 2.0, hi + 2.0)                          # mostly outside
            kind = i % 5
            if kind == 4:                                                        # clearly infeasible
                b = box_max(a, lo, hi) + rng.uniform(0.05, 2.0)
            elif kind == 3:                                                      # loose constraint
                b = float(a @ u_nom) - rng.uniform(0.0, 1.0)
            else:                                                                # b = a.u for u in the box
                b = float(a @ rng.uniform(lo, hi))
            probs.append((u_nom, a, float(b), lo, hi))
    return probs


PROBLEMS = make_problems()


def objective(u, u_nom):
    return float(np.sum((u - u_nom) ** 2))


@pytest.mark.parametrize("solver", ["osqp", ACTIVE_SET])
def test_closed_form_against_qpsolvers(solver):
    n_infeasible, n_active = Counter(), Counter()           # per input dimension m
    for idx, (u_nom, a, b, lo, hi) in enumerate(PROBLEMS):
        u, ok = closed_form(u_nom, a, b, lo, hi)
        ref = reference(u_nom, a, b, lo, hi, solver)
        margin = box_max(a, lo, hi) - b
        assert ok == (margin >= 0), (idx, margin)
        assert (ref is None) == (not ok), (idx, solver, ok, ref)
        # the returned point is always inside the box
        assert np.all(u >= lo) and np.all(u <= hi), idx
        if not ok:
            n_infeasible[len(u_nom)] += 1
            # closest to feasible: maximises a . u over the box
            assert abs(float(a @ u) - box_max(a, lo, hi)) <= 1e-12 * (1 + np.abs(a).sum() * np.abs(hi).max()), idx
            continue
        scale = 1.0 + abs(b) + float(np.sum(np.abs(a) * np.maximum(np.abs(lo), np.abs(hi))))
        assert a @ u >= b - 1e-12 * scale, (idx, a @ u, b)                       # KKT: primal feasibility
        assert objective(u, u_nom) <= objective(ref, u_nom) + 1e-7, (idx, u, ref)  # optimality
        tol = 1e-5 if solver == "osqp" else 1e-7
        np.testing.assert_allclose(u, ref, atol=tol, rtol=0, err_msg=f"problem {idx}")
        n_active[len(u_nom)] += int(a @ np.clip(u_nom, lo, hi) < b)
    # the set exercises both branches substantially in every dimension
    assert all(n_infeasible[m] >= 30 and n_active[m] >= 30 for m in (1, 2, 3, 4)), (n_infeasible, n_active)


def test_closed_form_kkt_multiplier():
    """Independent KKT check: u = clip(u_nom + lam a) with lam >= 0 and lam (a.u - b) = 0."""
    for idx, (u_nom, a, b, lo, hi) in enumerate(PROBLEMS):
        u, ok = closed_form(u_nom, a, b, lo, hi)
        if not ok:
            continue
        if a @ np.clip(u_nom, lo, hi) >= b:
            np.testing.assert_array_equal(u, np.clip(u_nom, lo, hi))
            continue
        # constraint active: a . u = b, and free coordinates satisfy u_i - u_nom_i = lam a_i, lam > 0
        assert abs(a @ u - b) <= 1e-9 * (1 + abs(b) + np.abs(a).sum()), idx
        free = (u > lo + 1e-12) & (u < hi - 1e-12) & (a != 0)
        if np.any(free):
            lams = (u - u_nom)[free] / a[free]
            assert np.all(lams > -1e-12) and np.ptp(lams) <= 1e-8 * (1 + np.abs(lams).max()), (idx, lams)
            lam = lams.mean()
            np.testing.assert_allclose(u, np.clip(u_nom + lam * a, lo, hi), atol=1e-9, rtol=0)


def test_closed_form_simple_exact_cases():
    lo, hi = np.array([-1.0, -1.0]), np.array([1.0, 1.0])
    # inside and satisfied: exactly u_nom
    u, ok = closed_form(np.array([0.2, -0.3]), np.array([1.0, 0.0]), -5.0, lo, hi)
    assert ok and np.array_equal(u, [0.2, -0.3])
    # Euclidean projection onto the half-plane, box inactive
    u_nom, a, b = np.array([0.0, 0.0]), np.array([1.0, 2.0]), 1.0
    u, ok = closed_form(u_nom, a, b, lo, hi)
    np.testing.assert_allclose(u, u_nom + (b - a @ u_nom) / (a @ a) * a, atol=1e-15)
    # box active on one axis: a = (1, 1), b = 1.5, u_nom = (0.9, -0.9) -> (1, 0.5)
    u, ok = closed_form(np.array([0.9, -0.9]), np.array([1.0, 1.0]), 1.5, lo, hi)
    np.testing.assert_allclose(u, [1.0, 0.5], atol=1e-14)
    # infeasible: a = (1, 1), b = 2.5 > 2 -> (1, 1), flag False
    u, ok = closed_form(np.array([0.0, 0.0]), np.array([1.0, 1.0]), 2.5, lo, hi)
    assert not ok and np.array_equal(u, [1.0, 1.0])
    assert float(qp.feasibility_margin(jnp.array([1.0, -2.0]), 0.5, jnp.array(lo), jnp.array(hi))) == 2.5


def _persistent_sequence():
    solvers = {m: qp.PersistentOSQP(m) for m in (1, 2, 3, 4)}
    order = np.random.default_rng(5).permutation(len(PROBLEMS))     # interleave problems of all kinds
    for idx in order:
        u_nom, a, b, lo, hi = PROBLEMS[idx]
        u, ok = closed_form(u_nom, a, b, lo, hi)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = solvers[len(u_nom)].solve(u_nom, a, b, lo, hi)
        yield idx, u, ok, sol


def test_persistent_osqp_matches_closed_form():
    """One interleaved sweep of every problem through one PersistentOSQP per m: every infeasible problem
    gives None, every feasible one a solution equal to the closed form (>= 900 of them). Regression: a
    carried warm start once made OSQP stop at its iteration limit on the barely feasible PROBLEMS[511]
    after [315] and [306] (a spurious infeasible)."""
    n_solved = 0
    for idx, u, ok, sol in _persistent_sequence():
        assert (sol is None) == (not ok), (idx, ok, sol)
        if ok:
            n_solved += 1
            np.testing.assert_allclose(sol, u, atol=1e-6, rtol=0, err_msg=f"problem {idx}")
    assert n_solved >= 900


def test_persistent_osqp_minimal_repro_is_solved_fresh():
    """The barely feasible regression problem on a fresh object."""
    s = qp.PersistentOSQP(2)
    u, ok = closed_form(*PROBLEMS[511])
    with warnings.catch_warnings():
        warnings.simplefilter("ignore")
        sol = s.solve(*PROBLEMS[511])
    assert ok and sol is not None
    np.testing.assert_allclose(sol, u, atol=1e-6, rtol=0)


def test_library_qpsolvers_wrapper_matches_closed_form():
    for idx, (u_nom, a, b, lo, hi) in enumerate(PROBLEMS[::7]):
        u, ok = closed_form(u_nom, a, b, lo, hi)
        with warnings.catch_warnings():
            warnings.simplefilter("ignore")
            sol = qp.solve_qpsolvers(u_nom, a, b, lo, hi, solver=ACTIVE_SET)
        assert (sol is None) == (not ok), idx
        if ok:
            np.testing.assert_allclose(sol, u, atol=1e-7, rtol=0)
