"""The recommended quadrotor library (config/quadrotor_recommended_library.yaml) and its policy type
(maneuver in plcbf_ros/policies/quadrotor.py: heading, stop, swerve-then-brake, retreat) against NumPy written from the control laws of
their docstrings, and the closed-loop stability of every policy's velocity loop: the eigenvalues of
the 12-state linear model x' = A x + B u under u = pi(x), linearised at the policy's equilibrium."""
import math
from pathlib import Path

import jax
import jax.numpy as jnp
import numpy as np
import pytest

import plcbf_ros.policies  # noqa: F401  (registers every policy type)
from plcbf_ros.config import load_filter, load_library_entries, load_yaml, node_parameters
from plcbf_ros.core.registry import PolicyContext, build_library
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.models.quadrotor import quadrotor

REPO = Path(__file__).resolve().parents[2]
CFG = REPO / "config" / "quadrotor.yaml"
RECOMMENDED = REPO / "config" / "quadrotor_recommended_library.yaml"
PAPER = REPO / "config" / "quadrotor_library.yaml"

# airframe and attitude loop (shared/reference/quadrotor.md sections 1-2), paper state order
G, MASS, INERTIA, ARM, NU, U_MAX, DT, STEPS = 9.8, 3.0, 0.5, 0.3, 0.1, 10.0, 0.05, 80   # the paper's 4.0 s horizon
NAMES = ["x", "y", "z", "vx", "vy", "vz", "phi", "theta", "psi", "p", "q", "r"]
S = {n: i for i, n in enumerate(NAMES)}


def np_AB():
    """x'' = g theta, y'' = -g phi, z'' = sum u / m, phi'' = L (u1 - u3) / I, theta'' = L (u2 - u4) / I,
    psi'' = nu (u1 - u2 + u3 - u4) / I."""
    A, B = np.zeros((12, 12)), np.zeros((12, 4))
    for pos, vel in (("x", "vx"), ("y", "vy"), ("z", "vz"), ("phi", "p"), ("theta", "q"), ("psi", "r")):
        A[S[pos], S[vel]] = 1.0
    A[S["vx"], S["theta"]], A[S["vy"], S["phi"]] = G, -G
    B[S["vz"]] = [1 / MASS] * 4
    B[S["p"]] = [ARM / INERTIA, 0.0, -ARM / INERTIA, 0.0]
    B[S["q"]] = [0.0, ARM / INERTIA, 0.0, -ARM / INERTIA]
    B[S["r"]] = [NU / INERTIA, -NU / INERTIA, NU / INERTIA, -NU / INERTIA]
    return A, B


A_NP, B_NP = np_AB()


def np_attitude(x, a_xy, a_max=8.0, k_ang=10.0, kd_ang=4.0, kp_z=4.0, kd_z=3.0):
    """Accel -> motor forces: saturate |a_xy| <= a_max, theta_des = a_x / g, phi_des = -a_y / g,
    F = m a_z, torques I (k_ang (angle_des - angle) - kd_ang rate), explicit inverse of the mixer."""
    a = np.asarray(a_xy, float)
    if np.hypot(*a) > a_max:
        a = a * a_max / np.hypot(*a)
    F = MASS * (kp_z * (0.0 - x[S["z"]]) - kd_z * x[S["vz"]])
    ty = INERTIA * (k_ang * (a[0] / G - x[S["theta"]]) - kd_ang * x[S["q"]])
    tx = INERTIA * (k_ang * (-a[1] / G - x[S["phi"]]) - kd_ang * x[S["p"]])
    tz = INERTIA * (k_ang * (0.0 - x[S["psi"]]) - kd_ang * x[S["r"]])
    return np.array([F / 4 + tx / (2 * ARM) + tz / (4 * NU), F / 4 + ty / (2 * ARM) - tz / (4 * NU),
                     F / 4 - tx / (2 * ARM) + tz / (4 * NU), F / 4 - ty / (2 * ARM) - tz / (4 * NU)])


def vxy(x):
    return np.array([x[S["vx"]], x[S["vy"]]])


def np_track(x, speed, ang, kp_v):
    return np_attitude(x, kp_v * (speed * np.array([math.cos(ang), math.sin(ang)]) - vxy(x)))


def np_rollout(law, x0, steps=STEPS, substeps=10):
    """law(x, k) held over each dt, clipped to the box, classical RK4 (exact here: A^4 = 0)."""
    x, xs = np.asarray(x0, float), [np.asarray(x0, float)]
    h = DT / substeps
    for k in range(steps):
        u = np.clip(law(x, k), -U_MAX, U_MAX)
        for _ in range(substeps):
            k1 = A_NP @ x + B_NP @ u
            k2 = A_NP @ (x + 0.5 * h * k1) + B_NP @ u
            k3 = A_NP @ (x + 0.5 * h * k2) + B_NP @ u
            k4 = A_NP @ (x + h * k3) + B_NP @ u
            x = x + h / 6 * (k1 + 2 * k2 + 2 * k3 + k4)
        xs.append(x)
    return np.array(xs)


def ctx(path=None):
    lo, hi = -U_MAX * jnp.ones(4), U_MAX * jnp.ones(4)
    kw = {} if path is None else {"path": jnp.asarray(path, float), "path_len": jnp.asarray(len(path))}
    return PolicyContext(lo, hi, jnp.zeros(4), jnp.zeros((1, 4)), jnp.asarray(-1), jnp.asarray(False), 1.0, **kw)


def random_states(rng, n):
    """States with every component moving: tilts, rates, altitude errors (the box may bind)."""
    xs = []
    for _ in range(n):
        x = np.zeros(12)
        x[0:2] = rng.uniform(5, 95, 2)
        x[2] = rng.uniform(-0.5, 0.5)
        x[3:5] = rng.uniform(-4, 4, 2)
        x[5] = rng.uniform(-0.5, 0.5)
        x[6:9] = rng.uniform(-0.3, 0.3, 3)
        x[9:12] = rng.uniform(-1.5, 1.5, 3)
        xs.append(x)
    return xs


def policy_rows(lib):
    """{name: (group fn, params row, stateful)}: each library policy as the filter evaluates it (the
    group's dispatcher with its stacked parameters)."""
    out = {}
    for g, p in zip(lib.groups, lib.params):
        for j, i in enumerate(g.indices):
            out[lib.names[i]] = (g.fn, jax.tree_util.tree_map(lambda a, j=j: a[j], p), g.stateful, lib.types[i])
    return out


def given(entry, key, default):
    return float((entry.get("params") or {}).get(key, default))


@pytest.fixture(scope="module")
def recommended():
    entries = load_library_entries(RECOMMENDED)
    return entries, build_library(entries, quadrotor())


# ---------------------------------------------------------------- 1. the maneuver type against NumPy
def np_maneuver(x, k, psi1, speed, kp_v, switch_step=1e6, turn=0.0, speed2=0.0):
    """psi1 the remembered first-stage direction: speed along psi1 while k < switch_step, then speed2
    along psi1 + turn."""
    if k < switch_step:
        return np_track(x, speed, psi1, kp_v)
    return np_track(x, speed2, psi1 + turn, kp_v)


def np_first_direction(x0, heading, reverse, target=None, v_eps=0.1):
    """heading, or heading + the angle of -v (at rest: of p - target; else 0) for a retreat."""
    if not reverse:
        return heading
    v = vxy(x0)
    d = -v if np.hypot(*v) > v_eps else (np.array([x0[0], x0[1]]) - target if target is not None else np.zeros(2))
    if np.hypot(*d) == 0:
        d = np.array([1.0, 0.0])
    return heading + math.atan2(d[1], d[0])


CASES = {   # entry params -> the NumPy law's arguments
    "swerve": ({"count": 6, "params": {"heading": 0.3, "speed": 2.5, "switch_step": 12, "turn": 0.7, "speed2": 1.2}},
               dict(speed=2.5, kp_v=1.5, switch_step=12, turn=0.7, speed2=1.2), 0.3 + 2 * np.pi * np.arange(6) / 6, 0),
    "heading": ({"count": 4, "params": {"speed": 2.0, "kp_v": 1.0}},
                dict(speed=2.0, kp_v=1.0), 2 * np.pi * np.arange(4) / 4, 0),
    "stop": ({"params": {"speed": 0.0}}, dict(speed=0.0, kp_v=1.5), np.array([0.0]), 0),
    "retreat": ({"count": 5, "params": {"speed": 2.0, "reverse": 1, "spread": 2 * np.pi / 3, "heading": 0.1}},
                dict(speed=2.0, kp_v=1.5), 0.1 - np.pi / 3 + (2 * np.pi / 3) * np.arange(5) / 4, 1),
}


@pytest.mark.parametrize("case", sorted(CASES))
def test_maneuver_matches_numpy_on_random_states(case):
    entry, law, headings, reverse = CASES[case]
    lib = build_library([{"name": "m", "type": "maneuver", **entry}], quadrotor())
    names = lib.names
    assert len(names) == len(headings)
    rows = policy_rows(lib)
    path = np.array([[10.0, 10.0], [30.0, 10.0]])
    rng = np.random.default_rng(len(case))
    states = random_states(rng, 20)
    states[0][3:5] = 0.0                                       # at rest: away from the target (30, 10)
    states[1][3:5] = [0.05, -0.02]                             # below v_eps = 0.1
    for x in states:
        for name, h in zip(names, headings):
            fn, p, stateful, _ = rows[name]
            assert stateful
            # k = 0: the direction is read from the state (the memory passed in is ignored)
            u, psi1 = fn(jnp.asarray(x), jnp.asarray(0), p, ctx(path), jnp.asarray(9.0))
            psi_ref = np_first_direction(x, h, reverse, target=path[-1])
            assert float(psi1) == pytest.approx(psi_ref, abs=1e-12)
            np.testing.assert_allclose(np.asarray(u), np_maneuver(x, 0, psi_ref, **law), rtol=0, atol=1e-10)
            # k > 0: the remembered direction is kept, whatever the velocity now
            for k in (7, 11, 12, 40):
                u, psi1 = fn(jnp.asarray(x), jnp.asarray(k), p, ctx(path), jnp.asarray(1.25))
                assert float(psi1) == 1.25
                np.testing.assert_allclose(np.asarray(u), np_maneuver(x, k, 1.25, **law), rtol=0, atol=1e-10)
    if reverse:      # no path, at rest: +x turned by the heading
        fn, p, _, _ = rows[names[0]]
        x0 = np.array(states[0])
        _, psi1 = fn(jnp.asarray(x0), jnp.asarray(0), p, ctx(), jnp.asarray(0.0))
        assert float(psi1) == pytest.approx(headings[0], abs=1e-12)


def test_maneuver_spread_expansion():
    model = quadrotor()
    fan = build_library([{"name": "r", "type": "maneuver", "count": 3, "params": {"spread": 1.0}}], model)
    np.testing.assert_allclose(np.asarray(fan.params[0]["maneuver"]["heading"]), [-0.5, 0.0, 0.5], atol=1e-15)
    circle = build_library([{"name": "r", "type": "maneuver", "count": 4, "params": {"heading": 0.2}}], model)
    np.testing.assert_allclose(np.asarray(circle.params[0]["maneuver"]["heading"]),
                               0.2 + np.pi / 2 * np.arange(4), atol=1e-15)
    with pytest.raises(ValueError, match="spread"):
        build_library([{"name": "r", "type": "maneuver", "count": 3, "params": {"spread": "wide"}}], model)


# ---------------------------------------------------------------- 2. rollouts in the filter
OBSTACLES = np.array([[cx, cy, 0, 0, 0, 0, 7.0] for cx in (20, 40, 60, 80) for cy in (20, 40, 60, 80)]
                     + [[38.0, 14.0, 0, -1.5, 0.5, 0, 2.4]])
SMALL = [{"name": "swerve", "type": "maneuver", "count": 2, "params": {"heading": 0.5, "switch_step": 15}},
         {"name": "retreat", "type": "maneuver", "count": 3, "params": {"spread": 1.0, "reverse": 1}},
         {"name": "nominal", "type": "waypoint", "params": {"kp_v": 1.5}}]


@pytest.mark.parametrize("x0", [np.array([25.0, 10.5, 0.2, 3.0, -0.4, -0.1, 0, 0, 0, 0, 0, 0]),
                                np.array([30.5, 24.0, 0, 0.5, 2.5, 0, -0.2, 0.25, 0.1, -2.0, 1.5, 0.5])],
                         ids=["cruise", "tilted"])
def test_filter_rollouts_match_numpy(x0):
    """The filter's rollouts (exact integrator, memory carried through the scan) against RK4 of the laws."""
    filt = load_filter(CFG, overrides={"library": SMALL, "rollout_output": "states", "horizon": STEPS * DT})
    path = np.array([[10.0, 10.0], [30.0, 10.0], [30.0, 30.0]])
    _, info = filt.step(x0, make_snapshot(OBSTACLES, 1.0, filt.spec.max_obstacles), np.zeros(4), None, path)
    names = filt.policy_names
    for i in range(2):
        xs = np_rollout(lambda x, k, i=i: np_maneuver(x, k, 0.5 + np.pi * i, 3.0, 1.5, switch_step=15), x0)
        np.testing.assert_allclose(info.rollouts[names.index(f"swerve_{i}")], xs, rtol=1e-9, atol=1e-9)
        assert np.hypot(*xs[-1, 3:5]) < 0.5                  # braked (kp_v 1.5: a decaying oscillation) by the end
    for i, turn in enumerate((-0.5, 0.0, 0.5)):
        ang = np_first_direction(x0, turn, 1)
        xs = np_rollout(lambda x, k, ang=ang: np_track(x, 3.0, ang, 1.5), x0)
        np.testing.assert_allclose(info.rollouts[names.index(f"retreat_{i}")], xs, rtol=1e-9, atol=1e-9)
        # it flies opposite the start velocity (turned): the final displacement points along ang
        d = xs[-1, 0:2] - x0[0:2]
        assert np.dot(d, [np.cos(ang), np.sin(ang)]) > 0.8 * np.linalg.norm(d)


# ---------------------------------------------------------------- 3. closed-loop stability
def equilibrium(entry_type, row, k):
    """(x*, memory) where the policy's velocity loop is at rest at rollout step k: v_xy = v_des, every
    other state 0 (a_xy = 0, u = 0 inside the box)."""
    x = np.zeros(12)
    x[0:2] = 50.0
    if entry_type == "waypoint":                 # cruising on the segment (0, 50) -> (100, 50) at v_max
        x[3] = row["v_max"]
        return x, 0.0
    if entry_type == "stop":                     # hover
        return x, 0.0
    spd, ang = row.get("speed", 0.0), row.get("heading", 0.0)
    if row.get("reverse", 0.0) > 0.5:
        ang = 0.8                                # a retreat: any remembered direction
    if k >= row.get("switch_step", np.inf):
        spd, ang = row["speed2"], ang + row["turn"]
    x[3:5] = spd * np.array([np.cos(ang), np.sin(ang)])
    return x, ang


_JACOBIANS = {}


def _law_and_jacobian(fn, stateful):
    """jitted (u, du/dx) of one group's dispatcher at (x, k, params row, memory)."""
    key = (id(fn), stateful)
    if key not in _JACOBIANS:
        c = ctx(np.array([[0.0, 50.0], [100.0, 50.0]]))

        def law(z, k, p, mem):
            return fn(z, k, p, c, mem)[0] if stateful else fn(z, k, p, c)

        _JACOBIANS[key] = (fn, jax.jit(law), jax.jit(jax.jacfwd(law)))    # fn kept alive: its id stays unique
    return _JACOBIANS[key][1:]


def closed_loop_eigenvalues(fn, p, stateful, entry_type, k):
    row = {kk: float(v) for kk, v in p[entry_type].items()}
    x, mem = equilibrium(entry_type, row, k)
    law, jac = _law_and_jacobian(fn, stateful)
    args = (jnp.asarray(x), jnp.asarray(k), p, jnp.asarray(mem))
    u0 = np.asarray(law(*args))
    assert np.max(np.abs(u0)) < 1e-9, "not an equilibrium"      # the box and the a_xy saturation are inactive
    K = np.asarray(jac(*args))
    return np.linalg.eigvals(A_NP + B_NP @ K)


def stability_report(lib, k_late=70):
    """{name: (largest real part among the modes that are not free positions, number of zero modes)}."""
    out = {}
    for name, (fn, p, stateful, t) in policy_rows(lib).items():
        worst, zeros = -np.inf, 0
        # k >= 1: the memory (the remembered direction) is fixed along the rollout; k = 1 and k_late
        # are both stages of a swerve; the others do not depend on k
        for k in (1, k_late):
            ev = closed_loop_eigenvalues(fn, p, stateful, t, k)
            z = np.abs(ev) < 1e-9
            zeros = max(zeros, int(z.sum()))
            worst = max(worst, float(np.max(ev[~z].real)))
        out[name] = (worst, zeros)
    return out


def test_recommended_library_is_stable(recommended):
    """Every policy of the shipped library: all modes decay at >= 0.3 /s except the free positions
    (2 for velocity trackers, 1 along the segment for the waypoint law)."""
    _, lib = recommended
    for name, (worst, zeros) in stability_report(lib).items():
        assert worst < -0.3, f"{name}: slowest mode Re = {worst:.3f}"
        assert zeros == (1 if name == "nominal" else 2), name


def test_paper_gains_are_unstable():
    """The check catches the reference gains: kp_v = 7 > kd_ang = 4 (Routh-Hurwitz of
    v''' + kd_ang v'' + k_ang v' + k_ang kp_v v = 0) has a growing oscillation; kp_v = 3 is stable."""
    lib = build_library(load_library_entries(PAPER), quadrotor())
    report = stability_report(lib)
    assert all(worst > 0.4 for worst, _ in report.values()), report
    # the cubic's roots for the velocity loop, from its coefficients
    for kp, unstable in ((7.0, True), (3.0, False), (1.5, False)):
        roots = np.roots([1.0, 4.0, 10.0, 10.0 * kp])
        lib1 = build_library([{"name": "h", "type": "heading", "params": {"kp_v": kp}}], quadrotor())
        worst, _ = stability_report(lib1)["h"]
        assert worst == pytest.approx(np.max(roots.real), abs=1e-9)
        assert (worst > 0) == unstable


# ---------------------------------------------------------------- 4. the library file
def test_recommended_library_file(recommended):
    entries, lib = recommended
    names = lib.names
    assert len(names) == 87
    counts = {t: lib.types.count(t) for t in set(lib.types)}
    assert counts == {"maneuver": 86, "waypoint": 1}
    assert len(lib.groups) == 2                                # one vmapped group per type
    assert names[:2] == ("fast_00", "fast_01") and names[-2:] == ("stop", "nominal")
    kinds = {e["name"]: e for e in entries}
    assert sorted({given(e, "speed", -1) for e in entries if e["type"] == "maneuver"}) == [0.0, 1.5, 3.0, 4.0, 4.5]
    assert given(kinds["swerve"], "speed2", -1) == 0.0 and given(kinds["swerve"], "switch_step", 0) == 20
    assert given(kinds["retreat"], "reverse", 0) == 1
    # every velocity loop in the library is stable by Routh-Hurwitz: kp_v < kd_ang
    for e in entries:
        assert given(e, "kp_v", 1.5) < given(e, "kd_ang", 4.0), e["name"]


def test_quadrotor_yaml_defaults_to_the_recommended_library():
    params = node_parameters(load_yaml(CFG), "safety_filter")
    assert params["library_file"] == RECOMMENDED.name and params["library_count"] == 0
    filt = load_filter(CFG)
    assert len(filt.policy_names) == 87 and filt.policy_names[-1] == "nominal"
    assert filt.spec.horizon_steps == 60                      # 3.0 s (the paper's 4.0 s: quadrotor_paper.yaml)
    # the paper's library is kept for the Table II rows: 64 headings at 3 m/s, kp_v 7, + the nominal
    paper = load_library_entries(PAPER)
    assert [(e["type"], e.get("count"), (e.get("params") or {}).get("kp_v")) for e in paper] == \
        [("heading", 64, 7.0), ("waypoint", None, 7.0)]
