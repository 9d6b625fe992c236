"""The speed paths of the core (commit f538dab and verify_step) against independent computations:

1. constraints.h's custom forward rule (tangent of the active term only) and its transposition
   (reverse mode) against central differences of a NumPy brute-force min; state-bound terms left out
   when no bound is finite.
2. rollout.library_values_and_step_derivatives with tangent_layout rows / vmap / reverse against a
   NumPy rollout with a held first input (values and central differences in that input), for the
   quadrotor (exact ZOH) and the double integrator (RK4, with a half-plane and a state bound).
3. Libraries above SINGLE_GROUP_MAX with several types (one group per type, Library.order): per-policy
   H, pi(x), rollouts and the held-step condition of a 20-policy mixed quadrotor library against
   one-policy libraries and against NumPy.
4. methods.pl_cbf.verify_step (config/quadrotor.yaml ships it): in a sampled warehouse closed loop, the
   applied command is the candidate u(l) = pi + l (u_qp - pi), l in BACKTRACK, that the rule picks,
   with H_next(u(l)) from a NumPy rollout and u_qp from an independent solve of the QP.
"""
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, load_filter
from plcbf_ros.core.constraints import FAR, constraint_terms, h as h_fn, make_constraint_params
from plcbf_ros.methods.pl_cbf import BACKTRACK
from plcbf_ros.models import default_env
import plcbf_ros.policies  # noqa: F401  (registers every policy type)
from plcbf_ros.core.registry import SINGLE_GROUP_MAX, PolicyContext, build_library
from plcbf_ros.core.rollout import batched_values, library_values_and_step_derivatives
from plcbf_ros.core.snapshot import Snapshot, make_snapshot
from plcbf_ros.core.status import Status
from plcbf_ros.scenarios.closed_loop import run_episode
from plcbf_ros.scenarios.quadrotor import WarehouseWorld, WaypointPlanner

REPO = Path(__file__).resolve().parents[2]
QUAD_CFG = REPO / "test" / "data" / "quadrotor_reference_setup.yaml"   # one 2.3 m inflation
DI_CFG = REPO / "config" / "double_integrator.yaml"


# ================================================================ 1. h: custom JVP of the hard min
def np_centre(o, t, d, box=None):
    """Predicted centre c(t) = c + v t and its rate, mirrored once at the box walls (c < lo -> 2 lo - c,
    c > hi -> 2 hi - c, box [x_lo, x_hi, y_lo, y_hi] on the first two position coordinates)."""
    c, v = o[:d] + t * o[3:3 + d], o[3:3 + d].copy()
    if box is not None:
        for j in range(2):
            lo, hi = box[2 * j], box[2 * j + 1]
            if c[j] < lo or c[j] > hi:
                c[j], v[j] = 2 * (lo if c[j] < lo else hi) - c[j], -v[j]
    return c, v


def np_terms(x, t, obs, obs_mask, hp, hp_mask, r, lo, hi, pos, box=None):
    """Every constraint value (masked rows left out), written from the constraints.py docstring."""
    p = np.asarray(x, float)[list(pos)]
    d = len(pos)
    out = []
    for o, on in zip(obs, obs_mask):
        if on:
            out.append(("obs", np.linalg.norm(p - np_centre(o, t, d, box)[0]) - o[6] - r))
    for row, on in zip(hp, hp_mask):
        if on:
            nrm = np.linalg.norm(row[:3])
            out.append(("hp", float(row[:d] @ p) / nrm - row[3] / nrm - r))
    for j in range(len(x)):
        if np.isfinite(lo[j]):
            out.append(("lo", x[j] - lo[j]))
        if np.isfinite(hi[j]):
            out.append(("hi", hi[j] - x[j]))
    return out


H_CASES = {
    # n, position indices, obstacles [x y z vx vy vz r] (last row masked, placed where it would be active),
    # half-planes [nx ny nz offset], state bounds
    "planar": dict(n=5, pos=(3, 1),
                   obs=[[0.5, 0.2, 0.0, -0.4, 0.3, 0.0, 0.6], [-1.5, 1.2, 0.0, 0.8, -0.5, 0.0, 0.4],
                        [1.2, -1.4, 0.0, 0.0, 0.9, 0.0, 0.5], [0.0, 0.0, 0.0, 5.0, 5.0, 0.0, 9.0]],
                   hp=[[0.0, 2.0, 0.0, -3.0], [-1.0, -1.0, 0.0, -2.5]],
                   lo=[-1.0, -np.inf, -np.inf, -np.inf, -0.6], hi=[np.inf, np.inf, 1.5, np.inf, 0.9]),
    "spatial": dict(n=6, pos=(0, 1, 2),
                    obs=[[0.6, -0.3, 0.4, 0.2, 0.5, -0.3, 0.5], [-1.0, 1.0, -0.5, -0.6, 0.0, 0.7, 0.7],
                         [0.0, 0.0, 0.0, 3.0, -2.0, 1.0, 9.0]],
                    hp=[[0.0, 0.0, 1.0, -2.2], [1.0, 1.0, 1.0, -4.0]],
                    lo=[-np.inf, -np.inf, -np.inf, -0.7, -np.inf, -np.inf],
                    hi=[np.inf, np.inf, np.inf, np.inf, 1.1, 0.8]),
    # obstacles predicted to bounce off the walls of an obstacle_box (the quadrotor config's option)
    "planar_box": dict(n=4, pos=(0, 1), box=[-1.2, 1.4, -1.5, 1.0],
                       obs=[[1.0, 0.0, 0.0, 2.0, 0.3, 0.0, 0.3], [-0.5, 0.6, 0.0, -0.4, 1.5, 0.0, 0.25],
                            [0.3, -1.0, 0.0, -1.8, -0.6, 0.0, 0.35], [0.0, 0.0, 0.0, 1.0, 1.0, 0.0, 9.0]],
                       hp=[[0.0, 1.0, 0.0, -2.2], [1.0, 0.0, 0.0, -2.1]],
                       lo=[-np.inf, -np.inf, -0.9, -np.inf], hi=[np.inf, np.inf, np.inf, 1.3]),
}


def _h_setup(case):
    c = H_CASES[case]
    obs = np.asarray(c["obs"], float)
    mask = np.ones(len(obs), bool)
    mask[-1] = False
    snap = Snapshot(jnp.asarray(obs), jnp.asarray(mask), jnp.asarray(1.0))
    box = c.get("box")
    cp = make_constraint_params(c["n"], 0.25, c["hp"], c["lo"], c["hi"],
                                **({} if box is None else {"obstacle_box": box}))
    hp = np.asarray(c["hp"], float)
    ref = dict(obs=obs, obs_mask=mask, hp=hp, hp_mask=np.ones(len(hp), bool), r=0.25,
               lo=np.asarray(c["lo"], float), hi=np.asarray(c["hi"], float), pos=c["pos"], box=box)
    return c, snap, cp, ref


def _np_h(x, t, ref):
    return min(v for _, v in np_terms(x, t, **ref))


def _sample_points(c, ref, rng, per_kind):
    """Random (x, t) whose two smallest constraint values differ by > 1e-3 (no tie within the FD step),
    ``per_kind`` with each kind of term (obstacle, half-plane, lower, upper bound) active."""
    pts = {k: [] for k in ("obs", "hp", "lo", "hi")}
    for _ in range(20000):
        x = rng.uniform(-2.0, 2.0, c["n"])
        t = rng.uniform(0.0, 2.0)
        terms = sorted(np_terms(x, t, **ref), key=lambda kv: kv[1])
        if terms[1][1] - terms[0][1] > 1e-3 and len(pts[terms[0][0]]) < per_kind:
            pts[terms[0][0]].append((x, t, terms[0][0]))
        if min(len(v) for v in pts.values()) == per_kind:
            break
    assert min(len(v) for v in pts.values()) == per_kind, {k: len(v) for k, v in pts.items()}
    return [p for v in pts.values() for p in v]


@pytest.mark.parametrize("case", sorted(H_CASES))
def test_h_forward_and_reverse_derivatives_match_central_differences(case):
    c, snap, cp, ref = _h_setup(case)
    pos = c["pos"]
    rng = np.random.default_rng(5)
    pts = _sample_points(c, ref, rng, 10)
    X = jnp.asarray(np.array([p[0] for p in pts]))
    T = jnp.asarray(np.array([p[1] for p in pts]))
    DX = jnp.asarray(rng.normal(size=X.shape))
    DT = jnp.asarray(rng.normal(size=T.shape))

    def hx(x, t):
        return h_fn(x, t, snap, cp, pos)

    @jax.jit
    def everything(X, T, DX, DT):
        values, tangents = jax.vmap(lambda x, t, dx, dt: jax.jvp(hx, (x, t), (dx, dt)))(X, T, DX, DT)
        gx, gt = jax.vmap(jax.grad(hx, argnums=(0, 1)))(X, T)        # reverse mode: the rule transposed
        return values, tangents, gx, gt, jax.vmap(jax.jacfwd(hx))(X, T)

    values, tangents, gx, gt, jac = everything(X, T, DX, DT)
    eps = 1e-6
    mirrored = 0
    for i, (x, t, kind) in enumerate(pts):
        assert float(values[i]) == pytest.approx(_np_h(x, t, ref), abs=1e-12)
        dx, dt = np.asarray(DX[i]), float(DT[i])
        fd_dir = (_np_h(x + eps * dx, t + eps * dt, ref) - _np_h(x - eps * dx, t - eps * dt, ref)) / (2 * eps)
        fd_x = np.array([(_np_h(x + eps * e, t, ref) - _np_h(x - eps * e, t, ref)) / (2 * eps) for e in np.eye(len(x))])
        fd_t = (_np_h(x, t + eps, ref) - _np_h(x, t - eps, ref)) / (2 * eps)
        assert float(tangents[i]) == pytest.approx(fd_dir, abs=1e-7), (case, kind, x, t)
        np.testing.assert_allclose(np.asarray(gx[i]), fd_x, rtol=0, atol=1e-7, err_msg=f"{case} {kind}")
        np.testing.assert_allclose(np.asarray(jac[i]), fd_x, rtol=0, atol=1e-7)
        assert float(gt[i]) == pytest.approx(fd_t, abs=1e-7)
        # the explicit time dependence: -e . c'(t) of the active (moving) obstacle (c' = v, or mirrored), else none
        if kind == "obs":
            centres = [np_centre(o, t, len(pos), ref["box"]) for o in ref["obs"]]
            j = int(np.argmin([np.linalg.norm(x[list(pos)] - c[0]) - o[6] if on else np.inf
                               for c, o, on in zip(centres, ref["obs"], ref["obs_mask"])]))
            diff = x[list(pos)] - centres[j][0]
            assert float(gt[i]) == pytest.approx(-(diff / np.linalg.norm(diff)) @ centres[j][1], abs=1e-12)
            assert abs(float(gt[i])) > 1e-3
            mirrored += int(np.any(centres[j][1] != ref["obs"][j][3:3 + len(pos)]))
        else:
            assert float(gt[i]) == 0.0
        # half-plane / bound: the gradient is the (normalised) normal / +-e_j exactly
        if kind in ("lo", "hi"):
            assert sorted(np.abs(np.asarray(gx[i]))) == [0.0] * (len(x) - 1) + [1.0]
    assert (mirrored >= 3) == ("box" in c), mirrored         # the mirrored prediction was active


def test_h_masked_rows_never_active():
    """All rows masked, no half-plane, no bound: h = FAR with zero derivatives, although the masked rows
    sit on the robot (a raw distance far below 0) and move fast."""
    obs = np.array([[0.0, 0.0, 0.0, 4.0, -3.0, 0.0, 5.0], [0.1, 0.0, 0.0, -2.0, 1.0, 0.0, 3.0]])
    snap = Snapshot(jnp.asarray(obs), jnp.zeros(2, bool), jnp.asarray(1.0))
    cp = make_constraint_params(4, 0.5)
    x = jnp.asarray([0.05, 0.02, 1.0, -1.0])
    vg = jax.jit(jax.value_and_grad(lambda x, t, snap: h_fn(x, t, snap, cp, (0, 1)), argnums=(0, 1)))
    val, (gx, gt) = vg(x, 0.3, snap)
    assert float(val) == FAR
    assert np.all(np.asarray(gx) == 0.0) and float(gt) == 0.0
    # one real obstacle far away: it is the active term, not the masked rows next to the robot
    mask = jnp.asarray([False, True])
    obs[1, :2] = [6.0, 0.0]
    val, (gx, gt) = vg(x, 0.3, Snapshot(jnp.asarray(obs), mask, jnp.asarray(1.0)))
    c = obs[1, :2] + 0.3 * obs[1, 3:5]
    diff = np.asarray(x[:2]) - c
    assert float(val) == pytest.approx(np.linalg.norm(diff) - 3.0 - 0.5, abs=1e-12)
    e = diff / np.linalg.norm(diff)
    np.testing.assert_allclose(np.asarray(gx), [e[0], e[1], 0.0, 0.0], rtol=0, atol=1e-12)
    assert float(gt) == pytest.approx(-e @ obs[1, 3:5], abs=1e-12)


def test_h_exact_tie_uses_the_first_active_term():
    """p = (0, 0), t = 0: the obstacle at (3, 4) (r 1, moving along +x) and the half-plane y >= -4 both read
    3.75 exactly (robot radius 0.25). The rule differentiates the first minimiser, the obstacle (no
    average of the two): gradient (-0.6, -0.8), dh/dt = -e . v = 0.6; along d = (0, 1), where the obstacle
    stays the minimum, that is the one-sided derivative."""
    snap = Snapshot(jnp.asarray([[3.0, 4.0, 0.0, 1.0, 0.0, 0.0, 1.0]]), jnp.asarray([True]), jnp.asarray(1.0))
    cp = make_constraint_params(4, 0.25, [[0.0, 1.0, 0.0, -4.0]])

    @jax.jit
    def derivs(x, t, d):
        hx = lambda x, t: h_fn(x, t, snap, cp, (0, 1))            # noqa: E731
        return hx(x, t), jax.grad(hx, argnums=(0, 1))(x, t), jax.jvp(hx, (x, t), (d, 0.0))[1]

    ref = dict(obs=np.asarray(snap.obstacles), obs_mask=[True], hp=np.array([[0.0, 1.0, 0.0, -4.0]]), hp_mask=[True],
               r=0.25, lo=np.full(4, -np.inf), hi=np.full(4, np.inf), pos=(0, 1))
    val, (gx, gt), along = derivs(jnp.zeros(4), 0.0, jnp.asarray([0.0, 1.0, 0.0, 0.0]))
    assert [v for _, v in np_terms(np.zeros(4), 0.0, **ref)] == [3.75, 3.75] and float(val) == 3.75
    np.testing.assert_allclose(np.asarray(gx), [-0.6, -0.8, 0.0, 0.0], rtol=0, atol=1e-15)
    assert float(gt) == pytest.approx(0.6, abs=1e-15)
    one_sided = (_np_h(np.array([0.0, 1e-7, 0.0, 0.0]), 0.0, ref) - 3.75) / 1e-7
    assert float(along) == pytest.approx(-0.8, abs=1e-15) and one_sided == pytest.approx(-0.8, abs=1e-6)


TERMS = jax.jit(lambda x, t, snap, cp: constraint_terms(x, t, snap, cp, (0, 1)))
H_OF = jax.jit(lambda x, t, snap, cp: h_fn(x, t, snap, cp, (0, 1)))


def test_infinite_state_bounds_are_left_out():
    obs = np.array([[1.0, 2.0, 0.0, 0.5, -0.5, 0.0, 0.4], [-1.0, 0.5, 0.0, 0.0, 0.0, 0.0, 0.3],
                    [0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
    snap = make_snapshot(obs[:2], max_obstacles=3)          # M = 3 rows, the last one padding
    x = np.array([0.2, -0.4, 0.7, 0.1])
    for hp, K in ((None, 1), ([[0.0, 1.0, 0.0, -1.0], [1.0, 0.0, 0.0, -2.0]], 2)):
        cp = make_constraint_params(4, 0.2, hp, [-np.inf] * 4, [np.inf] * 4)
        assert cp.state_lower is None and cp.state_upper is None
        assert make_constraint_params(4, 0.2, hp).state_lower is None
        terms = np.asarray(TERMS(jnp.asarray(x), 0.7, snap, cp))
        assert terms.shape == (3 + K,)
        ref = dict(obs=obs, obs_mask=np.array([True, True, False]), hp=np.zeros((0, 4)) if hp is None else np.array(hp),
                   hp_mask=np.ones(0 if hp is None else K, bool), r=0.2, lo=np.full(4, -np.inf), hi=np.full(4, np.inf),
                   pos=(0, 1))
        brute = sorted(v for _, v in np_terms(x, 0.7, **ref))
        # the real terms are the brute-force ones; masked rows read FAR
        np.testing.assert_allclose(np.sort(terms)[:len(brute)], brute, rtol=0, atol=1e-12)
        assert np.all(np.sort(terms)[len(brute):] == FAR)
        assert float(H_OF(jnp.asarray(x), 0.7, snap, cp)) == pytest.approx(brute[0], abs=1e-12)
    # one finite bound: the 2n bound terms are back (infinite ones read FAR)
    cp = make_constraint_params(4, 0.2, None, None, [np.inf, np.inf, 0.75, np.inf])
    assert cp.state_lower is not None
    terms = np.asarray(TERMS(jnp.asarray(x), 0.7, snap, cp))
    assert terms.shape == (3 + 1 + 8,)
    assert np.sum(terms < FAR) == 3 and np.min(terms) == pytest.approx(0.05, abs=1e-12)


# ================================================================ NumPy quadrotor (from the equations)
# airframe, gains and library parameters of config/quadrotor.yaml and policies/quadrotor.py docstrings
G, MASS, IXX, IYY, IZZ, ARM, NU, U_MAX = 9.8, 3.0, 0.5, 0.5, 0.5, 0.3, 0.1, 10.0
QDT, QSTEPS, QROBOT_R, QALPHA, QEPS = 0.05, 60, 2.3, 6.0, 0.1   # horizon 3.0 s
A_MAX_XY, K_ANG, KD_ANG, KP_Z, KD_Z = 8.0, 10.0, 4.0, 4.0, 3.0
S = {n: i for i, n in enumerate(["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"])}


def np_quad_AB():
    """x'' = g theta, y'' = -g phi, z'' = sum u / m, phi'' = L (u1 - u3) / Ix, theta'' = L (u2 - u4) / Iy,
    psi'' = nu (u1 - u2 + u3 - u4) / Iz."""
    A, B = np.zeros((12, 12)), np.zeros((12, 4))
    for pos, vel in (("x", "vx"), ("y", "vy"), ("z", "vz"), ("phi", "p"), ("theta", "q"), ("psi", "r")):
        A[S[pos], S[vel]] = 1.0
    A[S["vx"], S["theta"]] = G
    A[S["vy"], S["phi"]] = -G
    B[S["vz"]] = 1.0 / MASS
    B[S["p"]] = [ARM / IXX, 0.0, -ARM / IXX, 0.0]
    B[S["q"]] = [0.0, ARM / IYY, 0.0, -ARM / IYY]
    B[S["r"]] = [NU / IZZ, -NU / IZZ, NU / IZZ, -NU / IZZ]
    return A, B


def np_quad_zoh(dt=QDT):
    """Exact ZOH by the terminating Taylor series (A^4 = 0): Ad = sum_k (A dt)^k / k!,
    Bd = sum_k A^k dt^(k+1) / (k+1)! B."""
    A, B = np_quad_AB()
    assert not np.any(np.linalg.matrix_power(A, 4))
    Ad = sum(np.linalg.matrix_power(A, k) * dt ** k / math.factorial(k) for k in range(4))
    Bd = sum(np.linalg.matrix_power(A, k) * dt ** (k + 1) / math.factorial(k + 1) for k in range(4)) @ B
    return Ad, Bd


QAD, QBD = np_quad_zoh()


def np_attitude(X, a):
    """Batched accel -> motor forces (not clipped): a_xy saturated to 8, altitude and yaw held, the
    wrench [F, tau_pitch, tau_roll, tau_yaw] mapped back by the explicit inverse of
    [sum u, L (u2 - u4), L (u1 - u3), nu (u1 - u2 + u3 - u4)]."""
    nrm = np.hypot(a[:, 0], a[:, 1])
    a = a * np.where(nrm > A_MAX_XY, A_MAX_XY / np.where(nrm > 0, nrm, 1.0), 1.0)[:, None]
    az = KP_Z * (0.0 - X[:, S["z"]]) - KD_Z * X[:, S["vz"]]
    F = MASS * az
    ty = IYY * (K_ANG * (a[:, 0] / G - X[:, S["theta"]]) - KD_ANG * X[:, S["q"]])
    tx = IXX * (K_ANG * (-a[:, 1] / G - X[:, S["phi"]]) - KD_ANG * X[:, S["p"]])
    tz = IZZ * (K_ANG * (0.0 - X[:, S["psi"]]) - KD_ANG * X[:, S["r"]])
    return np.stack([F / 4 + tx / (2 * ARM) + tz / (4 * NU), F / 4 + ty / (2 * ARM) - tz / (4 * NU),
                     F / 4 - tx / (2 * ARM) + tz / (4 * NU), F / 4 - ty / (2 * ARM) - tz / (4 * NU)], axis=1)


def np_law(spec, X, path):
    """Batched policy law, clipped to the box. spec: ('heading', angle) | ('stop',) | ('waypoint',)."""
    V = X[:, 3:5]
    if spec[0] == "heading":
        a = 7.0 * (3.0 * np.array([math.cos(spec[1]), math.sin(spec[1])]) - V)
    elif spec[0] == "stop" or path is None or len(path) == 0:
        a = -3.0 * V
    else:          # segment tracking toward path[-1] from path[-2]
        target, prev = np.asarray(path[-1], float), np.asarray(path[max(len(path) - 2, 0)], float)
        seg = target - prev
        s = seg / np.linalg.norm(seg) if np.linalg.norm(seg) > 0 else np.zeros(2)
        n = np.array([-s[1], s[0]])
        P = X[:, 0:2]
        d = (target - P) @ s
        v_long = np.where(d >= 0, 1.0, -1.0) * np.minimum(3.5, np.sqrt(2 * 8.0 * np.abs(d)))
        v_lat = np.clip(-1.2 * ((P - prev) @ n), -2.5, 2.5)
        v = v_long[:, None] * s + v_lat[:, None] * n
        sp = np.linalg.norm(v, axis=1)
        v = v * np.where(sp > 3.5, 3.5 / np.where(sp > 0, sp, 1.0), 1.0)[:, None]
        a = 7.0 * (v - V)
    return np.clip(np_attitude(X, a), -U_MAX, U_MAX)


def np_quad_rollout(spec, x0, U0, path, steps=QSTEPS + 1):
    """Rows of U0 (B, 4) held over the first step (as given, unclipped), then the policy (ZOH, clipped);
    returns the states (B, steps + 1, 12) at the samples 0..steps."""
    X = np.repeat(np.asarray(x0, float)[None], len(U0), axis=0)
    xs = [X]
    for k in range(steps):
        U = np.asarray(U0, float) if k == 0 else np_law(spec, X, path)
        X = X @ QAD.T + U @ QBD.T
        xs.append(X)
    return np.stack(xs, axis=1)


def np_clearances(P, obstacles, robot_r, box=None):
    """(B, K, M) clearance ||p_k - c(k dt)|| - r - r_robot of positions P (B, K, 2) at samples k, with
    c(t) = c + v t, mirrored once at the walls of box [x_lo, x_hi, y_lo, y_hi] when given
    (c < lo -> 2 lo - c, c > hi -> 2 hi - c)."""
    obstacles = np.asarray(obstacles, float)
    k = np.arange(P.shape[1]) * QDT
    C = obstacles[None, :, 0:2] + k[:, None, None] * obstacles[None, :, 3:5]
    if box is not None:
        lo, hi = np.asarray(box, float)[0::2], np.asarray(box, float)[1::2]
        C = np.where(C < lo, 2 * lo - C, np.where(C > hi, 2 * hi - C, C))
    return np.linalg.norm(P[:, :, None, :] - C[None], axis=-1) - obstacles[:, 6] - robot_r


def np_values(xs, obstacles, robot_r=QROBOT_R, box=None):
    """H = min over samples 0..N, H_next = min over 1..N+1 (hard min over the obstacles too) and the
    flat index of the active (sample, obstacle) of H_next, per row of xs (B, N + 2, n)."""
    d = np_clearances(xs[:, :, 0:2], obstacles, robot_r, box)
    nxt = d[:, 1:].reshape(len(d), -1)
    return d[:, :-1].reshape(len(d), -1).min(axis=1), nxt.min(axis=1), nxt.argmin(axis=1)


# ================================================================ 2. tangent layouts vs a NumPy held step
LAYOUTS = ("rows", "vmap", "reverse", "forward")
W = np.array([(10, 10), (30, 10), (30, 30), (50, 30), (50, 50), (70, 50), (70, 70), (90, 70), (90, 90)], float)
PILLARS = np.array([[cx, cy, 0, 0, 0, 0, 7.0] for cx in (20, 40) for cy in (20, 40)])
MOVERS = np.array([[24.0, 6.0, 0, -3.5, 0.2, 0, 2.4], [15.0, 17.0, 0, 0.4, -3.2, 0, 2.4],
                   [31.0, 15.0, 0, -1.0, -2.5, 0, 2.4]])
QUAD_OBSTACLES = np.concatenate([PILLARS, MOVERS])


def _box(filt):
    """The configured obstacle_box walls (config/quadrotor.yaml: obstacles predicted to bounce), or None."""
    box = getattr(filt.params.constraints, "obstacle_box", None)
    return None if box is None else np.asarray(box)


def _as_reported(rollouts, states):
    """FilterInfo.rollouts holds the states, or with rollout_output 'positions' the (x, y) columns only
    (the quadrotor's position indices (0, 1) are its first two states)."""
    width = np.asarray(rollouts).shape[-1]
    assert width in (2, 12)
    return states[..., :width]


def _ctx(model, u_nom, path, max_path):
    lo, hi = jnp.asarray(model.u_min, float), jnp.asarray(model.u_max, float)
    d = len(model.position_indices)
    padded = np.zeros((max_path, d))
    if path is not None:
        padded[:len(path)] = path
    return PolicyContext(lo, hi, jnp.asarray(u_nom, float), jnp.asarray(u_nom, float)[None], jnp.asarray(1),
                         jnp.asarray(False), 1.0, jnp.asarray(padded), jnp.asarray(0 if path is None else len(path)))


def _all_layouts(filt, ctx, snap, cp=None):
    """One jitted function returning library_values_and_step_derivatives for every layout."""
    spec, params = filt.spec, filt.params
    cp = params.constraints if cp is None else cp

    @jax.jit
    def run(x, u_check):
        return [library_values_and_step_derivatives(spec.model, spec.library.groups, params.policy_params, x,
                                                    default_env(), ctx, snap, cp, spec.dt, spec.horizon_steps,
                                                    spec.integrator, u_check=u_check, tangent_layout=layout)
                for layout in LAYOUTS]
    return run


def _check_against_held_step(outs, rollout, values, x0, u_pi_ref, u_check, m, eps=1e-5):
    """H, H_next, H_next(u_check), rollouts, pi(x0) and (where no active sample switches within eps)
    dH_next against central differences (step 1e-5: the rollout rounding is ~1e-14) of a NumPy rollout
    with the held first input.
    Returns (checked, total, largest |dH_next|)."""
    H, Hn, dHn, xs, u0, Hc = outs[0]
    for name, other in zip(LAYOUTS[1:], outs[1:]):
        for a, b, what in zip(outs[0], other, ("H", "H_next", "dH_next", "rollouts", "u0", "H_next(u_check)")):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-10, err_msg=f"{name}: {what}")
    checked = total = 0
    biggest = 0.0
    for i, u_pi in enumerate(u_pi_ref):
        np.testing.assert_allclose(np.asarray(u0[i]), u_pi, rtol=0, atol=1e-10)
        U = np.concatenate([u_pi[None], u_pi + eps * np.eye(m), u_pi - eps * np.eye(m), np.asarray(u_check)[None]])
        traj = rollout(i, x0, U)
        Hr, Hnr, act = values(traj)
        np.testing.assert_allclose(np.asarray(xs[i]), traj[0, :-1], rtol=0, atol=1e-9)
        assert float(H[i]) == pytest.approx(Hr[0], abs=1e-9)
        assert float(Hn[i]) == pytest.approx(Hnr[0], abs=1e-9)
        assert float(Hc[i]) == pytest.approx(Hnr[-1], abs=1e-9)
        total += 1
        if np.all(act[:1 + 2 * m] == act[0]):
            fd = (Hnr[1:1 + m] - Hnr[1 + m:1 + 2 * m]) / (2 * eps)
            np.testing.assert_allclose(np.asarray(dHn[i]), fd, rtol=0, atol=1e-8 * (1 + np.abs(fd).max()),
                                       err_msg=f"policy {i} at {x0}")
            checked += 1
            biggest = max(biggest, float(np.abs(fd).max()))
    return checked, total, biggest


QUAD_STATES = [np.r_[14.0, 9.5, 0.1, 2.5, 0.3, 0.0, 0.02, 0.05, 0.0, 0.1, -0.2, 0.0],
               np.r_[22.0, 11.0, -0.2, 3.0, -0.5, 0.1, -0.05, 0.1, 0.03, 0.4, 0.3, -0.1],
               np.r_[27.0, 13.0, 0.0, 0.5, 2.8, 0.0, 0.1, -0.1, 0.0, -1.0, 0.8, 0.2]]


def test_quadrotor_tangent_layouts_match_numpy_held_step():
    """3 headings + stop + waypoint (exact ZOH, 60 steps), pillars and moving obstacles: every layout equals
    the NumPy held step (H, H_next(pi), H_next(u_check), dH_next by central differences)."""
    # the NumPy reference has no sensing frontier (test/core/test_sensing_frontier.py checks that term)
    filt = load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library_stop.yaml", "library_count": 3,
                                            "sensing_range": 0.0})
    spec = filt.spec
    assert spec.library.names == ("heading_0", "heading_1", "heading_2", "stop", "nominal")
    assert len(spec.library.groups) == 1 and np.all(spec.library.order == np.arange(5))
    assert spec.integrator == "exact" and spec.horizon_steps == QSTEPS and spec.dt == QDT
    laws = [("heading", 2 * math.pi * i / 3) for i in range(3)] + [("stop",), ("waypoint",)]
    path = W[:2]
    u_nom = np.array([3.0, -2.0, 1.0, 0.5])
    snap = make_snapshot(QUAD_OBSTACLES, 1.0, spec.max_obstacles)
    run = _all_layouts(filt, _ctx(spec.model, u_nom, path, spec.max_path), snap)
    checked = total = 0
    biggest = 0.0
    for x0 in QUAD_STATES:
        outs = run(jnp.asarray(x0), jnp.asarray(u_nom))
        u_pi = [np_law(law, x0[None], path)[0] for law in laws]
        c, t, b = _check_against_held_step(outs, lambda i, x, U: np_quad_rollout(laws[i], x, U, path),
                                           lambda traj: np_values(traj, QUAD_OBSTACLES, box=_box(filt)), x0, u_pi,
                                           u_nom, 4)
        checked, total, biggest = checked + c, total + t, max(biggest, b)
    assert checked >= 0.8 * total and biggest > 1e-3, (checked, total, biggest)


# double integrator (config/double_integrator.yaml: a_max 0.5, RK4, dt 0.05, 5 s, robot radius 0.55) with a
# half-plane y >= -2 + r and the bound vy <= 1.2 added, so that every kind of term can be active
DI_A, DI_R = 0.5, 0.55
DI_OBSTACLES = np.array([[1.5, 0.4, 0.0, -0.3, 0.1, 0.0, 0.6], [-1.0, 2.0, 0.0, 0.2, -0.4, 0.0, 0.5],
                         [3.0, -1.2, 0.0, -0.5, 0.0, 0.0, 0.4]])
DI_HALFPLANE = [0.0, 1.0, 0.0, -2.0]
DI_VY_MAX = 1.2
# velocities off the stop policy's kink |v| = v_eps = 0.1 at a step boundary (v -+ 0.1 no multiple of a dt = 0.025)
DI_STATES = [np.array([-1.0, -0.5, 0.8137, 0.3121]), np.array([0.2, 1.0, 0.4063, 0.9111]),
             np.array([-2.0, -1.0, 1.0917, -0.6133]), np.array([1.0, -1.5, -0.3071, -0.4189])]


def np_di_law(name, X, u_nom):
    if name == "nominal":             # no plan: the nominal command held
        U = np.broadcast_to(np.asarray(u_nom, float), (len(X), 2))
    elif name == "stop":
        U = -DI_A * np.clip(X[:, 2:4] / 0.1, -1.0, 1.0)
    else:
        U = np.broadcast_to([0.0, DI_A if name == "up" else -DI_A], (len(X), 2))
    return np.clip(U, -DI_A, DI_A)


def np_di_rollout(name, x0, U0, u_nom, dt, steps):
    """Exact kinematics p += v dt + u dt^2 / 2, v += u dt (RK4 is exact for it) with U0 held first."""
    X = np.repeat(np.asarray(x0, float)[None], len(U0), axis=0)
    xs = [X]
    for k in range(steps):
        U = np.asarray(U0, float) if k == 0 else np_di_law(name, X, u_nom)
        X = np.concatenate([X[:, 0:2] + dt * X[:, 2:4] + 0.5 * dt ** 2 * U, X[:, 2:4] + dt * U], axis=1)
        xs.append(X)
    return np.stack(xs, axis=1)


def test_double_integrator_reverse_layout_matches_numpy_held_step():
    """The shipped double-integrator library with moving obstacles, a half-plane and a velocity bound, which
    are all active somewhere (the active terms of H_next cover obstacles, the half-plane and the bound)."""
    filt = load_filter(DI_CFG)
    spec = filt.spec
    assert spec.library.names == ("nominal", "stop", "up", "down") and spec.integrator == "rk4"
    steps, dt = spec.horizon_steps, spec.dt
    cp = make_constraint_params(4, DI_R, [DI_HALFPLANE], None, [np.inf, np.inf, np.inf, DI_VY_MAX])
    u_nom = np.array([0.3, -0.45])
    snap = make_snapshot(DI_OBSTACLES, 1.0, spec.max_obstacles)
    run = _all_layouts(filt, _ctx(spec.model, u_nom, None, 1), snap, cp)

    def values(traj):
        """H, H_next and the active (sample, term) with the half-plane and the bound as extra terms."""
        d = np_clearances(traj[:, :, 0:2], DI_OBSTACLES, DI_R)
        extra = np.stack([traj[:, :, 1] - DI_HALFPLANE[3] - DI_R, DI_VY_MAX - traj[:, :, 3]], axis=-1)
        d = np.concatenate([d, extra], axis=-1)
        nxt = d[:, 1:].reshape(len(d), -1)
        return d[:, :-1].reshape(len(d), -1).min(axis=1), nxt.min(axis=1), nxt.argmin(axis=1)

    names = spec.library.names
    checked = total = 0
    biggest = 0.0
    kinds = set()
    n_terms = len(DI_OBSTACLES) + 2
    for x0 in DI_STATES:
        outs = run(jnp.asarray(x0), jnp.asarray(u_nom))
        u_pi = [np_di_law(name, x0[None], u_nom)[0] for name in names]
        c, t, b = _check_against_held_step(
            outs, lambda i, x, U: np_di_rollout(names[i], x, U, u_nom, dt, steps + 1), values, x0, u_pi, u_nom, 2)
        checked, total, biggest = checked + c, total + t, max(biggest, b)
        for i, name in enumerate(names):
            traj = np_di_rollout(name, x0, u_pi[i][None], u_nom, dt, steps + 1)
            kinds.add(int(values(traj)[2][0]) % n_terms)
    assert checked >= 0.8 * total and biggest > 1e-3, (checked, total, biggest)
    assert {len(DI_OBSTACLES), len(DI_OBSTACLES) + 1} <= kinds and min(kinds) < len(DI_OBSTACLES), kinds


# ================================================================ 3. one group per type above SINGLE_GROUP_MAX
# 20 policies, types interleaved (stop, 9 headings, the waypoint nominal, 9 more headings): the per-type
# groups stop [0], heading [1..9, 11..19], waypoint [10] concatenate out of library order
LIB20 = [{"name": "stop", "type": "stop", "params": {"kp_v": 3.0}},
         {"name": "ha", "type": "heading", "count": 9, "params": {"speed": 3.0, "kp_v": 7.0}},
         {"name": "nominal", "type": "waypoint", "params": {"v_max": 3.5, "kp_v": 7.0, "k_lat": 1.2, "v_lat_max": 2.5}},
         {"name": "hb", "type": "heading", "count": 9, "params": {"speed": 3.0, "kp_v": 7.0, "heading": 0.35}}]
LAWS20 = ([("stop",)] + [("heading", 2.0 * math.pi * i / 9) for i in range(9)] + [("waypoint",)]
          + [("heading", 0.35 + 2.0 * math.pi * i / 9) for i in range(9)])


def _one_policy_entry(i):
    """Library entry i of LIB20 as a one-policy library."""
    law = LAWS20[i]
    if law[0] == "heading":
        return {"name": "one", "type": "heading", "params": {"speed": 3.0, "kp_v": 7.0, "heading": law[1]}}
    return dict(LIB20[0] if law[0] == "stop" else LIB20[2], name="one")


@pytest.fixture(scope="module")
def big():
    """The reference setup (one 2.3 m inflation, sampled condition, barrier_margin 0.1, verify_step) with LIB20."""
    return load_filter(QUAD_CFG, overrides={"library": LIB20, "sensing_range": 0.0})   # NumPy reference: no frontier


def test_big_library_groups_and_order(big):
    lib = big.spec.library
    assert len(lib) == 20 > SINGLE_GROUP_MAX
    assert lib.names == (("stop",) + tuple(f"ha_{i}" for i in range(9)) + ("nominal",)
                         + tuple(f"hb_{i}" for i in range(9)))
    assert [g.type_name for g in lib.groups] == ["stop", "heading", "waypoint"]
    assert [g.indices for g in lib.groups] == [(0,), tuple(range(1, 10)) + tuple(range(11, 20)), (10,)]
    concat = np.array([i for g in lib.groups for i in g.indices])
    assert not np.all(concat == np.arange(20))                 # group order is not library order
    np.testing.assert_array_equal(concat[lib.order], np.arange(20))
    headings = np.asarray(lib.params[1]["heading"]["heading"])
    np.testing.assert_allclose(headings, [LAWS20[i][1] for i in lib.groups[1].indices], rtol=0, atol=1e-15)
    spec = big.spec
    assert spec.resolved_tangent_layout() == "forward" and spec.tangent_layout == "auto"
    assert spec.verify_step and spec.cbf_condition == "sampled" and float(big.params.barrier_margin) == QEPS
    # at most 16 policies: one dispatching group in library order
    small = build_library(LIB20[:3], spec.model)
    assert len(small) == 11 and len(small.groups) == 1 and np.all(small.order == np.arange(11))


def test_tangent_layout_config_key():
    for layout in ("rows", "vmap", "reverse", "forward"):
        filt = load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4, "tangent_layout": layout})
        assert filt.spec.tangent_layout == layout == filt.spec.resolved_tangent_layout()
    # auto: forward at every library size
    for count in (15, 16):
        assert load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": count}).spec.resolved_tangent_layout() == "forward"
    with pytest.raises(ConfigError, match=r"^tangent_layout"):
        load_filter(QUAD_CFG, overrides={"tangent_layout": "columns"})
    with pytest.raises(ConfigError, match=r"^tangent_layout"):
        load_filter(QUAD_CFG, overrides={"tangent_layout": 3})


BIG_STATES = QUAD_STATES + [np.r_[12.0, 9.0, 0.0, 1.5, 0.2, 0.0, 0.0, 0.03, 0.0, 0.0, 0.1, 0.0]]


def test_big_library_matches_one_policy_libraries_and_numpy(big):
    """FilterInfo of the 20-policy filter (3 groups, reverse layout) in library order: H, pi(x), rollouts equal
    those of each policy alone in a one-policy library, and NumPy; H + dt (LfH + LgH . pi) = H_next(pi)."""
    spec, params = big.spec, big.params
    path = W[:3]
    u_nom = np.array([2.0, -1.0, 0.5, 3.0])
    snap = make_snapshot(QUAD_OBSTACLES, 1.0, spec.max_obstacles)
    ctx = _ctx(spec.model, u_nom, path, spec.max_path)
    single = {}          # one jitted rollout per policy type; the parameters are traced

    def one_policy(i, x):
        lib = build_library([_one_policy_entry(i)], spec.model)
        if lib.types[0] not in single:
            groups = lib.groups
            single[lib.types[0]] = jax.jit(lambda p, x: batched_values(
                spec.model, groups, p, jnp.concatenate([x, jnp.zeros(1)])[None], default_env(), ctx, snap,
                params.constraints, spec.dt, spec.horizon_steps, spec.integrator))
        H, (xs, u0) = single[lib.types[0]](lib.params, jnp.asarray(x))
        return float(H[0, 0]), np.asarray(xs[0]), np.asarray(u0[0])

    eps = 1e-5
    checked = total = 0
    for x0 in BIG_STATES:
        _, info = big.step(x0, snap, u_nom, None, path)
        for i, law in enumerate(LAWS20):
            H1, xs1, u1 = one_policy(i, x0)
            assert info.H[i] == pytest.approx(H1, abs=1e-10), big.policy_names[i]
            np.testing.assert_allclose(info.u_policy[i], u1, rtol=0, atol=1e-10)
            np.testing.assert_allclose(info.rollouts[i], _as_reported(info.rollouts, xs1), rtol=0, atol=1e-10)
            # NumPy: pi(x0), the rollout, H, and the held step H + dt (LfH + LgH . u) = H_next(u) at u = pi,
            # with dt LgH = dH_next / du (central differences) where the secant check left it alone
            u_pi = np_law(law, x0[None], path)[0]
            np.testing.assert_allclose(info.u_policy[i], u_pi, rtol=0, atol=1e-10)
            U = np.concatenate([u_pi[None], u_pi + eps * np.eye(4), u_pi - eps * np.eye(4), u_nom[None]])
            traj = np_quad_rollout(law, x0, U, path)
            H, Hn, act = np_values(traj, QUAD_OBSTACLES, box=_box(big))
            np.testing.assert_allclose(info.rollouts[i], _as_reported(info.rollouts, traj[0, :-1]), rtol=0, atol=1e-9)
            assert info.H[i] == pytest.approx(H[0], abs=1e-9)
            lin = lambda u: info.H[i] + QDT * (info.LfH[i] + info.LgH[i] @ u)      # noqa: E731
            assert lin(u_pi) == pytest.approx(Hn[0], abs=1e-9), big.policy_names[i]
            assert lin(u_nom) <= Hn[-1] + 1e-9                                     # never over-predicts u_nom
            if lin(u_nom) < Hn[-1] - 1e-9 and np.all(act[:9] == act[0]):           # not tilted, smooth
                fd = (Hn[1:5] - Hn[5:9]) / (2 * eps)
                np.testing.assert_allclose(QDT * info.LgH[i], fd, rtol=0, atol=1e-8 * (1 + np.abs(fd).max()),
                                           err_msg=big.policy_names[i])
                checked += 1
            total += 1
    assert checked >= 0.5 * total, (checked, total)


# ================================================================ 4. verify_step in a sampled closed loop
def np_box_qp(u_nom, a, b, lo=-U_MAX, hi=U_MAX):
    """argmin ||u - u_nom||^2 over the box with a . u >= b, by bisection on the KKT multiplier
    (u(lam) = clip(u_nom + lam a), a . u(lam) non-decreasing); None when infeasible."""
    if a @ np.clip(u_nom, lo, hi) >= b:
        return np.clip(u_nom, lo, hi)
    if np.sum(np.where(a > 0, a * hi, a * lo)) < b:
        return None
    lo_lam, hi_lam = 0.0, 1.0
    while a @ np.clip(u_nom + hi_lam * a, lo, hi) < b:
        hi_lam *= 2.0
    for _ in range(200):
        mid = 0.5 * (lo_lam + hi_lam)
        lo_lam, hi_lam = (lo_lam, mid) if a @ np.clip(u_nom + mid * a, lo, hi) >= b else (mid, hi_lam)
    return np.clip(u_nom + hi_lam * a, lo, hi)


VERIFY_TRIAL, VERIFY_STEPS = 4, 64     # close encounters with moving obstacles from step ~40 on


def test_verify_step_applies_the_backtracking_rule(big):
    """Each step of a sampled warehouse closed loop: u_qp from an independent solve of the selected policy's
    QP (FilterInfo a = LgH, b = -alpha (H - eps) - LfH), the candidates u(l) = pi + l (u_qp - pi), their exact
    H_next(u(l)) from a NumPy rollout of the selected policy with u(l) held over the first step; the applied
    command must be the candidate with the largest l for which H_next(u(l)) - eps >= (1 - alpha dt)(H - eps),
    else the one with the largest H_next."""
    assert BACKTRACK == (1.0, 0.5, 0.25, 0.125, 0.0)
    lam = np.asarray(BACKTRACK)
    world = WarehouseWorld.sampled(np.random.default_rng([0, VERIFY_TRIAL]))
    planner = WaypointPlanner()
    record = []

    def on_step(k, x, info):
        t = k * world.dt
        record.append((x.copy(), info, planner.path.copy(), world.visible_obstacles(x, t)))

    ep = run_episode(world, planner, big, steps=VERIFY_STEPS, on_step=on_step)
    assert len(record) == VERIFY_STEPS and not ep.collided
    counts = dict(qp_active=0, backtracked=0, fallback=0, fallback_off_policy=0, changed_ok=0, infeasible=0,
                  ambiguous=0)
    for k, ((x, info, path, obstacles), u) in enumerate(zip(record, ep.u)):
        assert len(obstacles) <= big.spec.max_obstacles                     # the snapshot dropped none
        assert int(info.status) in (int(Status.OK), int(Status.NO_SAFE_POLICY), int(Status.QP_INFEASIBLE))
        sel = int(info.selected)
        law = LAWS20[sel]
        pi = np_law(law, x[None], path)[0]
        np.testing.assert_allclose(info.u_policy[sel], pi, rtol=0, atol=1e-9)
        a = info.LgH[sel]
        b = -QALPHA * (info.H[sel] - QEPS) - info.LfH[sel]
        u_qp = np_box_qp(info.u_nom, a, b)
        if u_qp is None or not info.qp_feasible:
            assert u_qp is None and not info.qp_feasible
            np.testing.assert_allclose(u, pi, rtol=0, atol=1e-12)           # the policy's own control
            counts["infeasible"] += 1
            continue
        counts["qp_active"] += np.linalg.norm(u_qp - np.clip(info.u_nom, -U_MAX, U_MAX)) > 1e-9
        cands = np.clip(pi[None] + lam[:, None] * (u_qp - pi)[None], -U_MAX, U_MAX)
        traj = np_quad_rollout(law, x, cands, path)
        H, Hn, _ = np_values(traj, obstacles, box=_box(big))
        assert info.H[sel] == pytest.approx(H[-1], abs=1e-9)                 # the l = 0 row is the policy
        need = (1.0 - QALPHA * QDT) * (H[-1] - QEPS) + QEPS
        ok = Hn >= need
        if np.any(np.abs(Hn - need) < 1e-7):                                  # the rule is decided by rounding
            counts["ambiguous"] += 1
            continue
        pick = int(np.argmax(ok)) if np.any(ok) else int(np.argmax(Hn))
        np.testing.assert_allclose(u, cands[pick], rtol=0, atol=1e-6, err_msg=f"step {k}: l = {lam[pick]}")
        # the applied command is one of the candidates, and away from pi it meets the exact condition
        assert min(np.abs(cands - u).max(axis=1)) < 1e-6
        if np.abs(u - pi).max() > 1e-6 and int(info.status) == int(Status.OK):
            if np.any(ok):
                assert Hn[pick] >= need
                counts["changed_ok"] += 1
            else:
                # typically 0 < H < eps, where the tightened condition asks H_next > H and no candidate meets
                # it: the rule then applies the largest H_next, often away from pi (status OK), so 'u != pi
                # implies the exact condition' does not hold on such steps (10 of the 64 here)
                counts["fallback_off_policy"] += 1
        counts["backtracked"] += pick > 0 and np.abs(cands[pick] - cands[0]).max() > 1e-6
        counts["fallback"] += not np.any(ok)
    # the loop exercised the rule: active QPs, backtracking below l = 1, and almost no undecidable steps
    assert counts["qp_active"] >= 10 and counts["backtracked"] >= 5 and counts["changed_ok"] >= 10, counts
    assert counts["ambiguous"] <= 2, counts


def test_verify_step_config_errors():
    for overrides in ({"cbf_condition": "continuous"}, {"qp_backend": "osqp"}):
        with pytest.raises(ConfigError, match=r"^verify_step"):
            load_filter(QUAD_CFG, overrides=dict(overrides, library_count=4))
    with pytest.raises(ConfigError, match=r"^verify_step"):
        load_filter(QUAD_CFG, overrides={"library_count": 4, "verify_step": "yes"})
    # without it the same configurations load
    for overrides in ({"cbf_condition": "continuous"}, {"qp_backend": "osqp"}):
        assert not load_filter(QUAD_CFG, overrides=dict(overrides, library_count=4, verify_step=False)).spec.verify_step


# ================================================================ 5. rollout_precision float32 (recentred)
# The held-step setup of section 2 moved far from the origin (where float32 positions lose the most):
# the states, the pillars, the movers and the path shifted by FAR_SHIFT, the movers bouncing off the
# configured walls [2, 98]^2 (the NumPy reference mirrors them too).
FAR_SHIFT = np.array([58.0, 61.0])
F32_ATOL = 1e-5            # m: H, H_next, H_next(u_check), rollouts of the float32 rollout vs float64


def _shifted(rows):
    out = np.array(rows, float)
    out[:, 0:2] += FAR_SHIFT
    return out


def _f32_setup():
    filt = load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library_stop.yaml", "library_count": 3,
                                            "sensing_range": 0.0, "rollout_precision": "float32"})
    spec, params = filt.spec, filt.params
    assert spec.rollout_precision == "float32" and spec.model.translation_invariant
    laws = [("heading", 2 * math.pi * i / 3) for i in range(3)] + [("stop",), ("waypoint",)]
    return filt, laws


def test_float32_rollout_matches_numpy_held_step_far_from_origin():
    """precision 'float32': H, H_next, H_next(u_check) and the rollouts within F32_ATOL of the float64 NumPy
    held step, pi(x0) to 1e-10 (recomputed in float64), dH_next against central differences within
    float32 accuracy where the active term does not switch."""
    filt, laws = _f32_setup()
    spec, params = filt.spec, filt.params
    obstacles = _shifted(QUAD_OBSTACLES)
    path = W[:2] + FAR_SHIFT
    u_nom = np.array([3.0, -2.0, 1.0, 0.5])
    snap = make_snapshot(obstacles, 1.0, spec.max_obstacles)
    ctx = _ctx(spec.model, u_nom, path, spec.max_path)

    @jax.jit
    def run(x, u_check):
        return library_values_and_step_derivatives(spec.model, spec.library.groups, params.policy_params, x,
                                                   default_env(), ctx, snap, params.constraints, spec.dt,
                                                   spec.horizon_steps, spec.integrator, u_check=u_check,
                                                   tangent_layout="forward", precision="float32")
    box = _box(filt)
    assert box is not None
    checked = total = 0
    worst = {"H": 0.0, "dH": 0.0}
    eps = 1e-5
    for x0 in QUAD_STATES:
        x0 = x0.copy()
        x0[0:2] += FAR_SHIFT
        H, Hn, dHn, xs, u0, Hc = [np.asarray(v) for v in run(jnp.asarray(x0), jnp.asarray(u_nom))]
        assert H.dtype == np.float64 and dHn.dtype == np.float64
        for i, law in enumerate(laws):
            u_pi = np_law(law, x0[None], path)[0]
            np.testing.assert_allclose(u0[i], u_pi, rtol=0, atol=1e-10)
            U = np.concatenate([u_pi[None], u_pi + eps * np.eye(4), u_pi - eps * np.eye(4), u_nom[None]])
            traj = np_quad_rollout(law, x0, U, path)
            Hr, Hnr, act = np_values(traj, obstacles, box=box)
            np.testing.assert_allclose(xs[i][:, 0:2], traj[0, :-1, 0:2], rtol=0, atol=F32_ATOL)
            for got, want in ((H[i], Hr[0]), (Hn[i], Hnr[0]), (Hc[i], Hnr[-1])):
                assert abs(got - want) <= F32_ATOL, (i, got, want)
                worst["H"] = max(worst["H"], abs(got - want))
            total += 1
            if np.all(act[:9] == act[0]):
                fd = (Hnr[1:5] - Hnr[5:9]) / (2 * eps)
                np.testing.assert_allclose(dHn[i], fd, rtol=0, atol=1e-6 * (1 + np.abs(fd).max()))
                worst["dH"] = max(worst["dH"], float(np.abs(dHn[i] - fd).max()))
                checked += 1
    assert checked >= 0.8 * total, (checked, total)
    print("float32 vs NumPy float64, largest deviations:", worst)


def test_recentre_is_exact_in_float64():
    """rollout.recentre moves the obstacles, the walls, a half-plane, position bounds and the path with the
    start: the float64 forward values of the recentred world equal those of the original to rounding (the
    half-plane and the bounds are active: leaving either out changes some H)."""
    from plcbf_ros.core.rollout import recentre

    filt, _ = _f32_setup()
    spec, params = filt.spec, filt.params
    n = spec.model.n
    snap = make_snapshot(_shifted(QUAD_OBSTACLES), 1.0, spec.max_obstacles)
    u_nom = np.array([3.0, -2.0, 1.0, 0.5])
    ctx = _ctx(spec.model, u_nom, W[:2] + FAR_SHIFT, spec.max_path)

    def world(x0, halfplane=True, bounds=True):
        """y >= y0 - 4 + r (n = (0.2, 1) normalised), x >= x0 - 1.5, y <= y0 + 1, the walls [2, 98]^2."""
        lo, hi = np.full(n, -np.inf), np.full(n, np.inf)
        if bounds:
            lo[0], hi[1] = x0[0] - 1.5, x0[1] + 1.0
        hp = [[0.2, 1.0, 0.0, 0.2 * x0[0] + x0[1] - 4.0]] if halfplane else None
        return make_constraint_params(n, QROBOT_R, hp, lo, hi, obstacle_box=[2.0, 98.0, 2.0, 98.0])

    def values(x, sn, c, cx):
        return library_values_and_step_derivatives(spec.model, spec.library.groups, params.policy_params, x,
                                                   default_env(), cx, sn, c, spec.dt, spec.horizon_steps,
                                                   spec.integrator, u_check=jnp.asarray(u_nom),
                                                   tangent_layout="forward")

    @jax.jit
    def both(x, cp):
        xr, sr, cr, cxr, s = recentre(spec.model, x, snap, cp, ctx)
        out = values(xr, sr, cr, cxr)
        return values(x, snap, cp, ctx), out[:3] + (out[3] + s,) + out[4:], s

    active = {"halfplane": 0, "bounds": 0}
    for x0 in QUAD_STATES:
        x0 = x0.copy()
        x0[0:2] += FAR_SHIFT
        ref, moved, s = both(jnp.asarray(x0), world(x0))
        np.testing.assert_array_equal(np.asarray(s)[0:2], x0[0:2])
        for a, b, what in zip(ref, moved, ("H", "H_next", "dH_next", "rollouts", "u0", "H_next(u_check)")):
            np.testing.assert_allclose(np.asarray(b), np.asarray(a), rtol=0, atol=1e-9, err_msg=what)
        for key, cp in (("halfplane", world(x0, halfplane=False)), ("bounds", world(x0, bounds=False))):
            active[key] += int(np.sum(np.abs(np.asarray(both(jnp.asarray(x0), cp)[0][0]) - np.asarray(ref[0])) > 1e-3))
    assert active["halfplane"] >= 1 and active["bounds"] >= 1, active


def test_rollout_precision_config_key():
    filt = load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library.yaml", "library_count": 4})
    assert filt.spec.rollout_precision == "float64"
    with pytest.raises(ConfigError, match=r"^rollout_precision"):
        load_filter(QUAD_CFG, overrides={"rollout_precision": "float32", "tangent_layout": "rows"})
    with pytest.raises(ConfigError, match=r"^rollout_precision"):
        load_filter(QUAD_CFG, overrides={"rollout_precision": "float16"})


# ================================================================ 6. policy_chunk (rollout.by_chunks)
def test_policy_chunks_match_one_scan_and_numpy(big):
    """LIB20 with policy_chunk 4: the 18 headings run as 5 chunks of 4 (the last padded with 2 copies), the
    stop and waypoint groups in their own scan; FilterInfo equals the one-scan filter's (policy_chunk 32,
    the default: no group is larger) to 1e-10, and the NumPy held step (H, rollouts, H_next(pi))."""
    chunked = load_filter(QUAD_CFG, overrides={"library": LIB20, "sensing_range": 0.0, "policy_chunk": 4})
    assert chunked.spec.policy_chunk == 4 and big.spec.policy_chunk == 32
    assert [len(g.indices) for g in chunked.spec.library.groups] == [1, 18, 1]
    path = W[:3]
    u_nom = np.array([2.0, -1.0, 0.5, 3.0])
    snap = make_snapshot(QUAD_OBSTACLES, 1.0, chunked.spec.max_obstacles)
    for x0 in BIG_STATES:
        _, info = chunked.step(x0, snap, u_nom, None, path)
        _, ref = big.step(x0, snap, u_nom, None, path)
        for what in ("H", "LgH", "LfH", "u_policy", "rollouts", "volume"):
            np.testing.assert_allclose(getattr(info, what), getattr(ref, what), rtol=0, atol=1e-10, err_msg=what)
        assert int(info.selected) == int(ref.selected)
        for i, law in enumerate(LAWS20):
            u_pi = np_law(law, x0[None], path)[0]
            np.testing.assert_allclose(info.u_policy[i], u_pi, rtol=0, atol=1e-10)
            traj = np_quad_rollout(law, x0, u_pi[None], path)
            H, Hn, _ = np_values(traj, QUAD_OBSTACLES, box=_box(chunked))
            np.testing.assert_allclose(info.rollouts[i], _as_reported(info.rollouts, traj[0, :-1]), rtol=0, atol=1e-9)
            assert info.H[i] == pytest.approx(H[0], abs=1e-9)
            assert info.H[i] + QDT * (info.LfH[i] + info.LgH[i] @ u_pi) == pytest.approx(Hn[0], abs=1e-9)


def test_policy_chunk_config_key():
    assert load_filter(QUAD_CFG, overrides={"library_count": 4}).spec.policy_chunk == 32
    assert load_filter(QUAD_CFG, overrides={"library_count": 4, "policy_chunk": 0}).spec.policy_chunk == 0
    with pytest.raises(ConfigError, match=r"^policy_chunk"):
        load_filter(QUAD_CFG, overrides={"library_count": 4, "policy_chunk": -1})


# ================================================================ 7. positions-only rollouts (forward layout)
def test_positions_only_rollouts_match_full_states():
    """positions_only: the scan keeps the rollouts' positions alone; every value equals the full-state run
    (to 1e-12) and the rollouts are its position columns; with a state bound (h reads more than the
    positions) the full states come back; in float32 too."""
    filt = load_filter(QUAD_CFG, overrides={"library_file": "quadrotor_library_stop.yaml", "library_count": 3,
                                            "sensing_range": 0.0})
    spec, params = filt.spec, filt.params
    n = spec.model.n
    u_nom = np.array([3.0, -2.0, 1.0, 0.5])
    snap = make_snapshot(QUAD_OBSTACLES, 1.0, spec.max_obstacles)
    ctx = _ctx(spec.model, u_nom, W[:2], spec.max_path)
    hi = np.full(n, np.inf)
    hi[S["vx"]] = 2.6
    bounded = make_constraint_params(n, QROBOT_R, None, None, hi, obstacle_box=[2.0, 98.0, 2.0, 98.0])

    @jax.jit
    def run(x, cp):
        return [library_values_and_step_derivatives(spec.model, spec.library.groups, params.policy_params, x,
                                                    default_env(), ctx, snap, cp, spec.dt, spec.horizon_steps,
                                                    spec.integrator, u_check=jnp.asarray(u_nom),
                                                    tangent_layout="forward", precision=prec, positions_only=po)
                for prec in ("float64", "float32") for po in (False, True)]
    names = ("H", "H_next", "dH_next", "rollouts", "u0", "H_next(u_check)")
    for x0 in QUAD_STATES:
        for cp, width in ((params.constraints, 2), (bounded, n)):
            full64, pos64, full32, pos32 = run(jnp.asarray(x0), cp)
            for full, po, tol in ((full64, pos64, 1e-12), (full32, pos32, 1e-5)):
                assert full[3].shape[-1] == n and po[3].shape[-1] == width
                for a, b, what in zip(full, po, names):
                    want = np.asarray(a)[..., :width] if what == "rollouts" else np.asarray(a)
                    np.testing.assert_allclose(np.asarray(b), want, rtol=0, atol=tol, err_msg=what)
