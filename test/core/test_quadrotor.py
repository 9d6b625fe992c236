"""Warehouse quadrotor model and policies (plcbf_ros/models/quadrotor.py, policies/quadrotor.py, the
count expansion and the exact integrator) against NumPy written from the equations
(models/quadrotor.py module docstring; shared/reference/quadrotor.md sections 1-2)."""
import copy
import math
from pathlib import Path

import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.config import ConfigError, build_filter, load_filter
from plcbf_ros.models import make_model
import plcbf_ros.policies  # noqa: F401  (registers every policy type)
from plcbf_ros.core.registry import PolicyContext, build_library, resolve_policy_type
from plcbf_ros.models.base import zoh_matrices
from plcbf_ros.models.quadrotor import QuadrotorParams, STATE_NAMES, linear_matrices, quadrotor, wrench_matrix
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.scenarios.quadrotor import WaypointPlanner

REPO = Path(__file__).resolve().parents[2]
CFG = REPO / "test" / "data" / "quadrotor_reference_setup.yaml"   # config/quadrotor.yaml, one 2.3 m inflation
# the nine warehouse waypoints (quadrotor.md section 4)
W = np.array([(10, 10), (30, 10), (30, 30), (50, 30), (50, 50), (70, 50), (70, 70), (90, 70), (90, 90)], float)

# airframe of the experiment (quadrotor.md section 1)
G, MASS, IXX, IYY, IZZ, ARM, NU, U_MAX = 9.8, 3.0, 0.5, 0.5, 0.5, 0.3, 0.1, 10.0
DT, STEPS = 0.05, 80       # the paper's 4.0 s horizon (mixed_filter)
ROBOT_R = 2.3
NAMES = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"]
S = {n: i for i, n in enumerate(NAMES)}


# ---------------------------------------------------------------- NumPy reference (from the equations)
def np_AB(m=MASS, Ix=IXX, Iy=IYY, Iz=IZZ, L=ARM, nu=NU, g=G):
    """x'' = g theta, y'' = -g phi, z'' = (u1+u2+u3+u4)/m, phi'' = L (u1 - u3) / Ix,
    theta'' = L (u2 - u4) / Iy, psi'' = nu (u1 - u2 + u3 - u4) / Iz."""
    A, B = np.zeros((12, 12)), np.zeros((12, 4))
    for pos, vel in (("x", "vx"), ("y", "vy"), ("z", "vz"), ("phi", "p"), ("theta", "q"), ("psi", "r")):
        A[S[pos], S[vel]] = 1.0
    A[S["vx"], S["theta"]] = g
    A[S["vy"], S["phi"]] = -g
    B[S["vz"]] = [1 / m] * 4
    B[S["p"]] = [L / Ix, 0.0, -L / Ix, 0.0]
    B[S["q"]] = [0.0, L / Iy, 0.0, -L / Iy]
    B[S["r"]] = [nu / Iz, -nu / Iz, nu / Iz, -nu / Iz]
    return A, B


A_NP, B_NP = np_AB()


def np_wrench(u, L=ARM, nu=NU):
    """[F, tau_pitch, tau_roll, tau_yaw] = [sum u, L (u2 - u4), L (u1 - u3), nu (u1 - u2 + u3 - u4)]."""
    u1, u2, u3, u4 = u
    return np.array([u1 + u2 + u3 + u4, L * (u2 - u4), L * (u1 - u3), nu * (u1 - u2 + u3 - u4)])


def np_wrench_inverse(F, ty, tx, tz, L=ARM, nu=NU):
    """The explicit inverse of quadrotor.md section 1 (coefficients 0.25, 1.667, 2.5)."""
    return np.array([F / 4 + tx / (2 * L) + tz / (4 * nu), F / 4 + ty / (2 * L) - tz / (4 * nu),
                     F / 4 - tx / (2 * L) + tz / (4 * nu), F / 4 - ty / (2 * L) - tz / (4 * nu)])


def rk4(x, u, dt, substeps, A=A_NP, B=B_NP):
    """Classical RK4 of x' = A x + B u with u held over dt."""
    h = dt / substeps
    for _ in range(substeps):
        k1 = A @ x + B @ u
        k2 = A @ (x + 0.5 * h * k1) + B @ u
        k3 = A @ (x + 0.5 * h * k2) + B @ u
        k4 = A @ (x + h * k3) + B @ u
        x = x + h / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
    return x


def np_attitude(x, a_xy, a_max=8.0, k_ang=10.0, kd_ang=4.0, kp_z=4.0, kd_z=3.0, z_ref=0.0):
    """quadrotor.md section 2, the accel -> input map (not clipped)."""
    a = np.asarray(a_xy, float)
    n = math.hypot(a[0], a[1])
    if n > a_max:
        a = a * a_max / n
    az = kp_z * (z_ref - x[S["z"]]) - kd_z * x[S["vz"]]
    theta_des, phi_des = a[0] / G, -a[1] / G
    F = MASS * az
    ty = IYY * (k_ang * (theta_des - x[S["theta"]]) - kd_ang * x[S["q"]])
    tx = IXX * (k_ang * (phi_des - x[S["phi"]]) - kd_ang * x[S["p"]])
    tz = IZZ * (k_ang * (0.0 - x[S["psi"]]) - kd_ang * x[S["r"]])
    return np_wrench_inverse(F, ty, tx, tz)


def vxy(x):
    return np.array([x[S["vx"]], x[S["vy"]]])


def pxy(x):
    return np.array([x[S["x"]], x[S["y"]]])


def np_heading(x, heading, speed=3.0, kp_v=7.0):
    return np_attitude(x, kp_v * (speed * np.array([math.cos(heading), math.sin(heading)]) - vxy(x)))


def np_stop(x, kp_v=3.0):
    return np_attitude(x, -kp_v * vxy(x))


def np_waypoint(x, path, v_max=3.5, kp_v=7.0, k_lat=1.2, v_lat_max=2.5):
    """Segment tracking of quadrotor.md section 2 toward path[-1] from path[-2]; no path: stop."""
    if path is None or len(path) == 0:
        return np_stop(x)
    target, prev = np.asarray(path[-1], float), np.asarray(path[max(len(path) - 2, 0)], float)
    p = pxy(x)
    seg = target - prev
    s = seg / np.linalg.norm(seg) if np.linalg.norm(seg) > 0 else np.zeros(2)
    n = np.array([-s[1], s[0]])
    d = float(np.dot(target - p, s))
    v_long = (1.0 if d >= 0 else -1.0) * min(v_max, math.sqrt(2 * 8.0 * abs(d)))
    v_lat = float(np.clip(-k_lat * np.dot(p - prev, n), -v_lat_max, v_lat_max))
    v = v_long * s + v_lat * n
    if np.linalg.norm(v) > v_max:
        v = v * v_max / np.linalg.norm(v)
    return np_attitude(x, kp_v * (v - vxy(x)))


def np_retrace_rollout(x0, path, steps=STEPS, speed=2.8, kp_v=6.0, threshold=1.0, substeps=10):
    """The retrace law of quadrotor.md section 2 (JAX-rollout form: the new index acts on the next step),
    starting at the previous waypoint len(path) - 2; returns the states and the index used per step."""
    x = np.asarray(x0, float)
    xs, idxs = [x], []
    idx = max(len(path) - 2, 0)
    for _ in range(steps):
        target = np.asarray(path[idx], float)
        e = target - pxy(x)
        dist = float(np.linalg.norm(e))
        v_des = e / dist * min(speed, math.sqrt(2 * 8.0 * dist))
        u = np.clip(np_attitude(x, kp_v * (v_des - vxy(x))), -U_MAX, U_MAX)
        idxs.append(idx)
        if dist < threshold and idx > 0:
            idx -= 1
        x = rk4(x, u, DT, substeps)
        xs.append(x)
    return np.array(xs), idxs


def np_rollout(policy, x0, steps=STEPS, substeps=10, clip=True):
    """Closed loop of a memoryless policy, input clipped to the box and held over each dt, fine RK4.
    (A^4 = 0 and u is held, so the exact solution is a degree-4 polynomial and RK4 is exact for it.)"""
    x = np.asarray(x0, float)
    xs = [x]
    for _ in range(steps):
        u = policy(x)
        if clip:
            u = np.clip(u, -U_MAX, U_MAX)
        x = rk4(x, u, DT, substeps)
        xs.append(x)
    return np.array(xs)


def np_H(xs, obstacles, r_robot=ROBOT_R):
    """min over the samples k = 0..N of the clearance to the constant-velocity obstacles (x-y only)."""
    best = np.inf
    for k, x in enumerate(xs):
        for o in obstacles:
            c = o[0:2] + k * DT * o[3:5]
            best = min(best, math.hypot(x[0] - c[0], x[1] - c[1]) - o[6] - r_robot)
    return best


def state(**kw):
    x = np.zeros(12)
    for k, v in kw.items():
        x[S[k]] = v
    return x


def ctx_with(path=None, path_len=None):
    lo, hi = -U_MAX * jnp.ones(4), U_MAX * jnp.ones(4)
    kw = {}
    if path is not None:
        kw = {"path": jnp.asarray(path, float), "path_len": jnp.asarray(len(path) if path_len is None else path_len)}
    return PolicyContext(lo, hi, jnp.zeros(4), jnp.zeros((1, 4)), jnp.asarray(-1), jnp.asarray(False), 1.0, **kw)


def type_params(type_name, **given):
    pt = resolve_policy_type(type_name, "quadrotor")
    return pt, {k: jnp.asarray(float(given.get(k, pt.defaults[k]))) for k in pt.schema}


# ---------------------------------------------------------------- 1. model
def test_state_and_input_names():
    model = make_model("quadrotor")
    assert model.state_names == tuple(NAMES) == STATE_NAMES
    assert model.input_names == ("u1", "u2", "u3", "u4")
    assert model.position_indices == (0, 1)
    assert model.u_min == (-10.0,) * 4 and model.u_max == (10.0,) * 4


@pytest.mark.parametrize("params", [{}, {"mass": 2.0, "Ix": 0.3, "Iy": 0.7, "Iz": 0.9, "arm": 0.25, "nu": 0.05,
                                         "g": 9.81}], ids=["reference", "other"])
def test_linear_matrices_match_equations(params):
    p = {"m": params.get("mass", MASS), "Ix": params.get("Ix", IXX), "Iy": params.get("Iy", IYY),
         "Iz": params.get("Iz", IZZ), "L": params.get("arm", ARM), "nu": params.get("nu", NU), "g": params.get("g", G)}
    A_ref, B_ref = np_AB(**p)
    A, B = linear_matrices(QuadrotorParams(**params))
    np.testing.assert_array_equal(A, A_ref)
    np.testing.assert_allclose(B, B_ref, rtol=1e-15, atol=0)
    model = quadrotor(**params)
    np.testing.assert_array_equal(model.linear[0], A_ref)
    rng = np.random.default_rng(0)
    for _ in range(3):
        x, u = rng.normal(size=12), rng.uniform(-10, 10, 4)
        np.testing.assert_allclose(np.asarray(model.xdot(jnp.asarray(x), jnp.asarray(u), None)),
                                   A_ref @ x + B_ref @ u, rtol=1e-14, atol=1e-14)
    # nilpotent: position <- velocity <- angle <- rate
    assert np.all(np.linalg.matrix_power(A_ref, 4) == 0) and np.any(np.linalg.matrix_power(A_ref, 3) != 0)


def test_bad_airframe_names_the_key():
    with pytest.raises(ValueError, match=r"model_params\.mass"):
        make_model("quadrotor", mass=0.0)
    with pytest.raises(ConfigError, match=r"model_params\.u_max"):
        load_filter(CFG, overrides={"model_params": {"u_max": -1.0}})


def test_wrench_map_invertible_and_thrust_to_weight():
    B2 = wrench_matrix()
    rng = np.random.default_rng(1)
    for _ in range(5):
        u = rng.uniform(-10, 10, 4)
        np.testing.assert_allclose(B2 @ u, np_wrench(u), rtol=1e-14, atol=1e-14)
        np.testing.assert_allclose(np_wrench_inverse(*(B2 @ u)), u, rtol=1e-12, atol=1e-12)
    assert abs(np.linalg.det(B2)) == pytest.approx(8 * ARM ** 2 * NU)        # 0.072
    model = quadrotor()
    p = QuadrotorParams()
    hover = p.mass * p.g
    assert hover == pytest.approx(29.4)
    ratio = (hover + sum(model.u_max)) / hover
    assert ratio == pytest.approx((29.4 + 40.0) / 29.4) and round(ratio, 2) == 2.36
    # the same from the dynamics: full thrust gives z'' = 40 / 3 on top of hovering against g
    assert (G + B_NP[S["vz"]] @ np.full(4, U_MAX)) / G == pytest.approx(ratio)


@pytest.mark.parametrize("dt", [0.05, 0.2])
def test_zoh_matrices_match_fine_rk4(dt):
    rng = np.random.default_rng(2)
    Ad, Bd = zoh_matrices(A_NP, B_NP, dt)
    for _ in range(3):
        x, u = rng.normal(size=12), rng.uniform(-10, 10, 4)
        np.testing.assert_allclose(Ad @ x + Bd @ u, rk4(x, u, dt, 1000), rtol=1e-11, atol=1e-11)
    # a generic (non-nilpotent) system, where RK4 is not exact: the Van Loan blocks
    A = rng.normal(size=(5, 5))
    B = rng.normal(size=(5, 2))
    Ad, Bd = zoh_matrices(A, B, dt)
    for _ in range(3):
        x, u = rng.normal(size=5), rng.normal(size=2)
        np.testing.assert_allclose(Ad @ x + Bd @ u, rk4(x, u, dt, 1000, A, B), rtol=1e-10, atol=1e-10)


# ---------------------------------------------------------------- 2. heading library, count expansion
def test_count_expansion_names_and_headings():
    model = quadrotor()
    lib = build_library([{"name": "heading", "type": "heading", "count": 8}], model)
    assert lib.names == tuple(f"heading_{i}" for i in range(8))
    np.testing.assert_allclose(np.asarray(lib.params[0]["heading"]["heading"]), np.arange(8) * 2 * np.pi / 8,
                               rtol=0, atol=1e-15)
    lib16 = build_library([{"name": "h", "type": "heading", "count": 16, "params": {"heading": 0.3, "speed": 2.0}},
                           {"name": "stop", "type": "stop"}], model)
    assert lib16.names == tuple(f"h_{i:02d}" for i in range(16)) + ("stop",)
    assert lib16.names[:3] == ("h_00", "h_01", "h_02") and lib16.names[15] == "h_15"
    np.testing.assert_allclose(np.asarray(lib16.params[0]["heading"]["heading"])[:16],
                               0.3 + np.arange(16) * 2 * np.pi / 16, rtol=0, atol=1e-15)
    assert np.all(np.asarray(lib16.params[0]["heading"]["speed"])[:16] == 2.0)
    assert build_library([{"name": "h", "type": "heading", "count": 1}], model).names == ("h_0",)
    assert build_library([{"name": "h", "type": "heading", "count": 11}], model).names[-1] == "h_10"
    assert build_library([{"name": "h", "type": "heading", "count": 10}], model).names[-1] == "h_9"
    assert build_library([{"name": "h", "type": "heading", "count": 101}], model).names[:2] == ("h_000", "h_001")


def test_library_count_override():
    paper = {"library_file": "quadrotor_library.yaml"}
    filt = load_filter(CFG, overrides={**paper, "library_count": 16})
    assert filt.policy_names == tuple(f"heading_{i:02d}" for i in range(16)) + ("nominal",)
    shipped = load_filter(CFG, overrides=paper)
    assert len(shipped.policy_names) == 65 and shipped.policy_names[-2:] == ("heading_63", "nominal")
    # the recommended library (quadrotor.yaml's default): library_count sets every entry's count
    rec = load_filter(CFG, overrides={"library_count": 2})
    assert len(rec.policy_names) == 5 * 2 + 2 and rec.policy_names[:2] == ("fast_0", "fast_1")
    stop = load_filter(CFG, overrides={"library_file": "quadrotor_library_stop.yaml", "library_count": 4})
    assert stop.policy_names == ("heading_0", "heading_1", "heading_2", "heading_3", "stop", "nominal")


def _accel_from_input_at_rest(u):
    """Invert the attitude loop at a level state (angles and rates 0): the commanded x-y acceleration
    (g theta_des, -g phi_des) from the pitch / roll torques of the motor forces, and F, tau_yaw."""
    F, ty, tx, tz = np_wrench(u)
    theta_des, phi_des = ty / (IYY * 10.0), tx / (IXX * 10.0)
    return np.array([G * theta_des, -G * phi_des]), F, tz


@pytest.mark.parametrize("count,offset", [(8, 0.0), (6, 0.4)])
def test_heading_direction_at_hover(count, offset):
    model = quadrotor()
    lib = build_library([{"name": "h", "type": "heading", "count": count, "params": {"heading": offset}}], model)
    fn = lib.groups[0].fn
    x = state(x=10.0, y=10.0)
    for i in range(count):
        row = {"_index": lib.params[0]["_index"][i], "_type": lib.params[0]["_type"][i],
               "heading": {k: v[i] for k, v in lib.params[0]["heading"].items()}}
        u = np.asarray(fn(jnp.asarray(x), 0, row, ctx_with()))
        assert np.all(np.abs(u) <= U_MAX)                   # nothing to clip at hover
        a, F, tz = _accel_from_input_at_rest(u)
        h = offset + 2 * np.pi * i / count
        # 7 * 3 > 8: saturated to |a| = 8 along the heading
        np.testing.assert_allclose(a, 8.0 * np.array([np.cos(h), np.sin(h)]), rtol=0, atol=1e-12)
        assert abs(F) < 1e-12 and abs(tz) < 1e-12
        np.testing.assert_allclose(u, np_heading(x, h), rtol=0, atol=1e-12)
        # signs: pitch torque L (u2 - u4) > 0 accelerates along +x (x'' = g theta), roll torque
        # L (u1 - u3) < 0 along +y (y'' = -g phi)
        xdd = B_NP @ u
        if abs(np.cos(h)) > 1e-6:
            assert np.sign(u[1] - u[3]) == np.sign(np.cos(h)) and np.sign(xdd[S["q"]]) == np.sign(np.cos(h))
        if abs(np.sin(h)) > 1e-6:
            assert np.sign(u[0] - u[2]) == -np.sign(np.sin(h)) and np.sign(xdd[S["p"]]) == -np.sign(np.sin(h))


def test_heading_and_stop_saturation():
    pt, prm = type_params("heading", heading=0.7)
    v_des = 3.0 * np.array([np.cos(0.7), np.sin(0.7)])
    for v, saturated in (((2.5, 1.8), False), ((2.0, 2.0), False), ((-1.0, 0.5), True), ((3.0, -2.0), True)):
        x = state(x=40.0, y=3.0, vx=v[0], vy=v[1])
        a_raw = 7.0 * (v_des - np.asarray(v))
        assert (np.linalg.norm(a_raw) > 8.0) == saturated
        a, _, _ = _accel_from_input_at_rest(np.asarray(pt.fn(jnp.asarray(x), 0, prm, ctx_with())))
        expect = a_raw * min(1.0, 8.0 / np.linalg.norm(a_raw))
        np.testing.assert_allclose(a, expect, rtol=0, atol=1e-12)
        assert np.linalg.norm(a) <= 8.0 + 1e-12
    pt, prm = type_params("stop")
    for v in ((1.0, -0.5), (3.0, 2.0)):
        x = state(vx=v[0], vy=v[1])
        a, _, _ = _accel_from_input_at_rest(np.asarray(pt.fn(jnp.asarray(x), 0, prm, ctx_with())))
        raw = -3.0 * np.asarray(v)
        np.testing.assert_allclose(a, raw * min(1.0, 8.0 / np.linalg.norm(raw)), rtol=0, atol=1e-12)


# ---------------------------------------------------------------- 3. waypoint policy vs the NumPy planner
def _planner_case(rng, k, last):
    """A random state whose planner index stays k: target not within 1 m and (unless k is the last
    waypoint) not passed along the segment."""
    target, prev = W[k], W[k - 1]
    s = (target - prev) / np.linalg.norm(target - prev)
    while True:
        p = prev + rng.uniform(-0.3, 1.3) * (target - prev) + rng.normal(scale=3.0, size=2)
        if np.linalg.norm(target - p) < 1.2:
            continue
        if k < last and np.dot(target - p, s) < 0.05:
            continue
        x = np.zeros(12)
        x[0:2] = p
        x[2] = rng.normal(scale=0.3)
        x[3:6] = rng.normal(scale=[2.0, 2.0, 0.3])
        x[6:9] = rng.normal(scale=0.08, size=3)
        x[9:12] = rng.normal(scale=0.3, size=3)
        return x


def test_waypoint_policy_matches_planner():
    pt, prm = type_params("waypoint")
    rng = np.random.default_rng(3)
    last = len(W) - 1
    checked, passed = 0, 0
    for k in (1, 2, 5, last):
        for j in range(6):
            x = _planner_case(rng, k, last)
            planner = WaypointPlanner()
            planner.wp_idx = k
            u_planner = planner.command(x)
            assert planner.wp_idx == k
            np.testing.assert_array_equal(planner.path, W[:k + 1])
            # the filter's path arrays: padded with zero rows beyond path_len
            padded = np.zeros((16, 2))
            padded[:k + 1] = W[:k + 1]
            for path, n in ((W[:k + 1], k + 1), (padded, k + 1)):
                u = np.clip(np.asarray(pt.fn(jnp.asarray(x), 0, prm, ctx_with(path, n))), -U_MAX, U_MAX)
                np.testing.assert_allclose(u, u_planner, rtol=0, atol=1e-9)
                np.testing.assert_allclose(u, np.clip(np_waypoint(x, W[:k + 1]), -U_MAX, U_MAX), rtol=0, atol=1e-9)
            checked += 1
            passed += np.dot(W[k] - x[0:2], W[k] - W[k - 1]) < 0
    assert checked == 24 and passed > 0            # the last segment's cases include passed targets (v_long < 0)


def test_waypoint_and_retrace_without_path_stop():
    rng = np.random.default_rng(4)
    for name in ("waypoint", "retrace"):
        pt, prm = type_params(name)
        for _ in range(3):
            x = rng.normal(size=12) * 0.5
            x[0:2] += 30.0
            args = (jnp.asarray(x), 0, prm)
            extra = (jnp.asarray(pt.init_state(prm, ctx_with())),) if pt.stateful else ()
            for ctx in (ctx_with(), ctx_with(np.zeros((4, 2)), 0)):
                if pt.stateful:
                    assert float(pt.init_state(prm, ctx)) == -1.0
                out = pt.fn(*args, ctx, *extra)
                u = np.asarray(out[0] if pt.stateful else out)
                np.testing.assert_allclose(u, np_stop(x), rtol=0, atol=1e-12)


# ---------------------------------------------------------------- 4. rollouts in the filter (exact integrator)
LIB = [
    {"name": "heading", "type": "heading", "count": 8, "params": {"speed": 3.0, "kp_v": 7.0, "heading": 0.1}},
    {"name": "stop", "type": "stop", "params": {"kp_v": 3.0}},
    {"name": "nominal", "type": "waypoint", "params": {"v_max": 3.5, "kp_v": 7.0, "k_lat": 1.2, "v_lat_max": 2.5}},
    {"name": "retrace", "type": "retrace", "params": {"speed": 2.8, "kp_v": 6.0, "threshold": 1.0}},
]
HEADINGS = 0.1 + np.arange(8) * 2 * np.pi / 8
OBSTACLES = np.array([[cx, cy, 0, 0, 0, 0, 7.0] for cx in (20, 40, 60, 80) for cy in (20, 40, 60, 80)]
                     + [[38.0, 14.0, 0, -1.5, 0.5, 0, 2.4], [28.0, 36.0, 0, 0.3, -3.0, 0, 2.4]])


@pytest.fixture(scope="module")
def mixed_filter():
    """config/quadrotor.yaml (integrator 'exact', sampled condition) with 8 headings, stop, waypoint
    and retrace over the paper's 4.0 s horizon: one compile for every rollout check."""
    return load_filter(CFG, overrides={"library": LIB, "rollout_output": "states", "sensing_range": 0.0,   # no frontier
                                       "horizon": STEPS * DT})


def _step(filt, x, path):
    snap = make_snapshot(OBSTACLES, 1.0, filt.spec.max_obstacles)
    return filt.step(x, snap, np.zeros(4), None, path)


def test_mixed_library_layout(mixed_filter):
    assert mixed_filter.spec.integrator == "exact" and mixed_filter.spec.horizon_steps == STEPS
    assert mixed_filter.policy_names == tuple(f"heading_{i}" for i in range(8)) + ("stop", "nominal", "retrace")


# start states: level, moving, and tilted/spinning (the attitude loop then saturates the motors)
ROLLOUT_STATES = [state(x=31.0, y=11.0),
                  state(x=25.0, y=10.5, vx=3.0, vy=-0.4, z=0.2, vz=-0.1),
                  state(x=30.5, y=24.0, vx=0.5, vy=2.5, theta=0.25, phi=-0.2, psi=0.1, q=1.5, p=-2.0, r=0.5)]


@pytest.mark.parametrize("sid", range(len(ROLLOUT_STATES)))
def test_rollouts_match_numpy(mixed_filter, sid):
    x0 = ROLLOUT_STATES[sid]
    path = W[:3]                                            # target (30, 30) from (30, 10)
    u, info = _step(mixed_filter, x0, path)
    names = mixed_filter.policy_names
    laws = [lambda x, h=h: np_heading(x, h) for h in HEADINGS] + [np_stop, lambda x: np_waypoint(x, path)]
    for i, law in enumerate(laws):
        xs = np_rollout(law, x0)
        np.testing.assert_allclose(info.rollouts[i], xs, rtol=1e-9, atol=1e-9, err_msg=names[i])
        np.testing.assert_allclose(info.u_policy[i], np.clip(law(x0), -U_MAX, U_MAX), rtol=0, atol=1e-10)
        assert info.H[i] == pytest.approx(np_H(xs, OBSTACLES), abs=1e-8), names[i]
    xs_r, _ = np_retrace_rollout(x0, path)
    np.testing.assert_allclose(info.rollouts[names.index("retrace")], xs_r, rtol=1e-9, atol=1e-9)
    assert np.all(np.abs(info.u_policy) <= U_MAX) and np.all(np.abs(u) <= U_MAX)
    if sid == 2:
        # the box is active here: the unclipped loop would give another trajectory
        assert np.max(np.abs(np.array([law(x0) for law in laws]))) > U_MAX
        assert np.any(np.isclose(np.abs(info.u_policy), U_MAX))
        unclipped = np_rollout(laws[0], x0, clip=False)
        assert np.max(np.abs(unclipped - info.rollouts[0])) > 1e-3
    if sid == 0:
        # from hover each heading policy flies along its heading: the velocity stays parallel to it
        # (the saturation keeps the direction of a_xy), altitude and yaw stay 0
        for i, h in enumerate(HEADINGS):
            e = np.array([np.cos(h), np.sin(h)])
            v = info.rollouts[i][:, 3:5]
            assert np.max(np.abs(v[:, 0] * e[1] - v[:, 1] * e[0])) < 1e-9
            assert np.all(v[1:] @ e > 0)
            assert (info.rollouts[i][-1, 0:2] - x0[0:2]) @ e > 8.0
            assert np.max(np.abs(info.rollouts[i][:, [2, 5, 8, 11]])) < 1e-9


def test_rollouts_without_path_stop(mixed_filter):
    x0 = ROLLOUT_STATES[1]
    _, info = _step(mixed_filter, x0, None)
    xs = np_rollout(np_stop, x0)
    for name in ("stop", "nominal", "retrace"):
        np.testing.assert_allclose(info.rollouts[mixed_filter.policy_names.index(name)], xs, rtol=1e-9, atol=1e-9)


@pytest.mark.parametrize("k", [3, 5, 6])
def test_retrace_steps_back_one_waypoint(mixed_filter, k):
    """Near W[k-1] (the previous waypoint of the path W[0..k]) the retrace rollout reaches it within 1 m,
    then turns toward W[k-2]."""
    path = W[:k + 1]
    prev, before = W[k - 1], W[k - 2]
    toward = (W[k] - prev) / np.linalg.norm(W[k] - prev)
    x0 = state(x=prev[0] + 2.5 * toward[0] + 0.6, y=prev[1] + 2.5 * toward[1] - 0.4,
               vx=1.5 * toward[0], vy=1.5 * toward[1])
    _, info = _step(mixed_filter, x0, path)
    traj = info.rollouts[mixed_filter.policy_names.index("retrace")]
    xs_np, idxs = np_retrace_rollout(x0, path)
    np.testing.assert_allclose(traj, xs_np, rtol=1e-9, atol=1e-9)
    d_prev = np.linalg.norm(traj[:, 0:2] - prev, axis=1)
    d_before = np.linalg.norm(traj[:, 0:2] - before, axis=1)
    reach = int(np.argmax(d_prev < 1.0))
    assert d_prev[reach] < 1.0 and 0 < reach < STEPS - 20
    assert idxs[reach] == k - 1 and idxs[reach + 1] == k - 2 and idxs[-1] == k - 2
    # after that step the target is W[k-2]: the rollout moves toward it (the velocity loop of the
    # reference gains overshoots, so the approach is not monotone)
    e = (before - traj[reach, 0:2]) / d_before[reach]
    assert (traj[-1, 0:2] - traj[reach, 0:2]) @ e > 4.0
    assert d_before[-1] < d_before[reach] - 4.0
    # the memory never skips W[k-2] (that would need a second approach within 1 m)
    assert min(idxs) == k - 2


def test_retrace_first_waypoint_holds(mixed_filter):
    """path = W[0..1]: the start index is W[0] and the memory cannot go below 0 (the rollout stays
    around W[0] instead of switching to the no-path stop law)."""
    x0 = state(x=12.0, y=10.5, vx=1.0)
    _, info = _step(mixed_filter, x0, W[:2])
    traj = info.rollouts[mixed_filter.policy_names.index("retrace")]
    xs_np, idxs = np_retrace_rollout(x0, W[:2])
    assert set(idxs) == {0}
    np.testing.assert_allclose(traj, xs_np, rtol=1e-9, atol=1e-9)
    d = np.linalg.norm(traj[:, 0:2] - W[0], axis=1)
    assert np.min(d[:-1]) < 1.0          # the step-back condition held, but idx > 0 did not: no stop (idx -1)
    assert np.max(d) < 3.5


# ---------------------------------------------------------------- 5. configuration errors name the key
def _heading_lib(**entry):
    return [{"name": "heading", "type": "heading", "params": {"speed": 3.0}, **entry},
            {"name": "stop", "type": "stop"}]


CONFIG_ERRORS = [
    ("count_zero", {"library": _heading_lib(count=0)}, r"library\[0\]\.count"),
    ("count_negative", {"library": _heading_lib(count=-3)}, r"library\[0\]\.count"),
    ("count_float", {"library": _heading_lib(count=2.5)}, r"library\[0\]\.count"),
    ("count_bool", {"library": _heading_lib(count=True)}, r"library\[0\]\.count"),
    ("count_string", {"library": _heading_lib(count="8")}, r"library\[0\]\.count"),
    ("count_no_expansion", {"library": [{"name": "h", "type": "heading", "count": 4},
                                        {"name": "stop", "type": "stop", "count": 2}]}, r"library\[1\]\.count"),
    ("unknown_field", {"library": _heading_lib(counts=8)}, r"library\[0\]: unknown key.*counts"),
    ("unknown_param", {"library": [{"name": "h", "type": "heading", "count": 4, "params": {"spead": 3.0}}]},
     r"library\[0\]\.params\.spead"),
    ("unknown_param_retrace", {"library": [{"name": "r", "type": "retrace", "params": {"treshold": 1.0}}]},
     r"library\[0\]\.params\.treshold"),
    ("library_count_no_count", {"library_file": "quadrotor_retrace_library.yaml", "library_count": 16},
     r"library_count"),
    ("library_count_float", {"library_count": 2.5}, r"library_count"),
    ("library_count_negative", {"library_count": -4}, r"library_count"),
    ("heading_on_other_model", {"model": "double_integrator", "integrator": "rk4",
                                "library": [{"name": "h", "type": "heading", "count": 4}]}, r"library\[0\]\.type"),
    ("exact_continuous_hold", {"policy_hold": "continuous"}, r"integrator"),
]


@pytest.mark.parametrize("name,overrides,pattern", CONFIG_ERRORS, ids=[c[0] for c in CONFIG_ERRORS])
def test_config_errors_name_the_key(name, overrides, pattern):
    with pytest.raises(ConfigError, match=pattern):
        load_filter(CFG, overrides=overrides)


def test_library_file_count_error_names_the_file_key(tmp_path):
    lib = tmp_path / "lib.yaml"
    lib.write_text("policies:\n  - {name: heading, type: heading, count: 0}\n")
    with pytest.raises(ConfigError, match=r"library_file\(lib\.yaml\)\.policies\[0\]\.count"):
        load_filter(CFG, overrides={"library_file": str(lib)})


@pytest.mark.parametrize("config", ["double_integrator.yaml", "highway.yaml"])
def test_exact_integrator_needs_linear_model(config):
    """The double integrator and the vehicle are not marked linear: 'exact' is an error naming integrator."""
    with pytest.raises(ConfigError, match=r"^integrator"):
        load_filter(REPO / "config" / config, overrides={"integrator": "exact"})
    load_filter(REPO / "config" / config, overrides={"integrator": "rk4"})     # the rest of the config is fine


def test_override_count_leaves_entries_alone():
    entries = [{"name": "h", "type": "heading", "count": 64, "params": {"speed": 3.0}}, {"name": "s", "type": "stop"}]
    saved = copy.deepcopy(entries)
    filt = build_filter({"model": "quadrotor", "library": entries, "library_count": 3})
    assert filt.policy_names == ("h_0", "h_1", "h_2", "s")
    assert entries == saved
