"""H_T and grad H_T (rollout.value_and_gradient, the filter's info.H / info.grad_H) against an
independent NumPy rollout of the double integrator (own RK4 / Euler, own policies, own h)."""
import jax
import jax.numpy as jnp
import numpy as np
import pytest

from plcbf_ros.core import rollout as rollout_mod
from plcbf_ros.config import build_filter
from plcbf_ros.core.constraints import make_constraint_params
from plcbf_ros.models import default_env
from plcbf_ros.models.double_integrator import double_integrator
from plcbf_ros.core.registry import POLICY_TYPES, PolicyContext
from plcbf_ros.core.snapshot import make_snapshot

A_MAX = 0.5
DT = 0.05
HORIZON = 3.0
STEPS = 60
ROBOT_R = 0.3
HALFPLANES = [[0.0, 1.0, 0.0, -3.0], [-1.0, 0.0, 0.0, -9.0]]      # y >= -3 + r, x <= 9 - r
STATE_UPPER = [None, None, 2.5, None]                              # vx <= 2.5
# types interleaved on purpose, so the library's group order differs from library order
LIBRARY = [
    {"name": "up", "type": "constant_input", "params": {"u": [0.0, 0.5]}},
    {"name": "stop", "type": "stop", "params": {"v_eps": 0.2}, "alpha": 2.0},
    {"name": "diag", "type": "constant_input", "params": {"u": [0.3, -0.9]}},   # clipped to the box
    {"name": "nominal", "type": "nominal"},
    {"name": "goal", "type": "go_to_goal", "params": {"goal": [5.0, 1.0], "kp": 0.4}},   # kd default 1.0
]
OBSTACLES = np.array([
    [0.5, 0.2, 0.0, -0.4, 0.1, 0.0, 1.0],
    [-2.0, 2.5, 0.0, 0.3, -0.5, 0.0, 0.7],
    [3.0, -1.0, 0.0, 0.0, 0.0, 0.0, 0.5],
])


def config(integrator, hold="zoh"):
    return {"model": "double_integrator", "model_params": {"a_max": A_MAX}, "library": LIBRARY,
            "horizon": HORIZON, "dt": DT, "integrator": integrator, "policy_hold": hold, "robot_radius": ROBOT_R,
            "max_obstacles": 5, "max_plan": 4, "halfplanes": [v for hp in HALFPLANES for v in hp],
            "state_upper": STATE_UPPER, "gradient": "forward"}


@pytest.fixture(scope="module", params=[("rk4", "zoh"), ("rk4", "continuous"), ("euler", "zoh")],
                ids=["rk4-zoh", "rk4-continuous", "euler"])
def filt(request):
    return build_filter(config(*request.param))


# ---------------------------------------------------------------- NumPy reference
def np_policy(entry, x, k, u_nom, plan):
    p, v = x[0:2], x[2:4]
    t = entry["type"]
    prm = entry.get("params", {})
    if t == "nominal":
        u = plan[min(k, len(plan) - 1)] if plan is not None else u_nom
    elif t == "constant_input":
        u = np.asarray(prm["u"], float)
    elif t == "stop":
        u = -A_MAX * np.clip(v / prm["v_eps"], -1.0, 1.0)
    elif t == "go_to_goal":
        u = prm["kp"] * (np.asarray(prm["goal"]) - p) - prm.get("kd", 1.0) * v
    else:
        raise AssertionError(t)
    return np.clip(u, -A_MAX, A_MAX)


def np_xdot(x, u):
    return np.array([x[2], x[3], u[0], u[1]])


def np_h_terms(x, t, obstacles):
    p = x[0:2]
    terms = []
    for o in obstacles:
        c = o[0:2] + t * o[3:5]
        terms.append(np.linalg.norm(p - c) - o[6] - ROBOT_R)
    for nx, ny, _, off in HALFPLANES:
        nrm = np.hypot(nx, ny)
        terms.append((nx * p[0] + ny * p[1]) / nrm - off / nrm - ROBOT_R)
    for j, ub in enumerate(STATE_UPPER):
        if ub is not None:
            terms.append(ub - x[j])
    return np.array(terms)


def np_rollout(entry, x0, integrator, u_nom, plan, obstacles, hold="zoh"):
    """hold='zoh': policy sampled at the step start and held over dt; 'continuous': at every stage."""
    xs, terms = [np.asarray(x0, float)], [np_h_terms(x0, 0.0, obstacles)]
    x = xs[0]
    for k in range(STEPS):
        u_step = np_policy(entry, x, k, u_nom, plan)

        def f(z):
            return np_xdot(z, u_step if hold == "zoh" else np_policy(entry, z, k, u_nom, plan))
        if integrator == "rk4":
            k1 = f(x)
            k2 = f(x + 0.5 * DT * k1)
            k3 = f(x + 0.5 * DT * k2)
            k4 = f(x + DT * k3)
            x = x + DT / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        else:
            x = x + DT * f(x)
        xs.append(x)
        terms.append(np_h_terms(x, (k + 1) * DT, obstacles))
    terms = np.array(terms)                                    # (STEPS + 1, n_terms)
    flat = int(np.argmin(terms))
    k_min, j_min = divmod(flat, terms.shape[1])
    return float(terms.min()), np.array(xs), (k_min, j_min)


def sample_states(seed, count):
    rng = np.random.default_rng(seed)
    out = []
    while len(out) < count:
        x = np.r_[rng.uniform(-4.0, 4.0, 2), rng.uniform(-1.2, 1.2, 2)]
        if np.min(np_h_terms(x, 0.0, OBSTACLES)) > 0.2:
            out.append(x)
    return out


# random states plus two that make the state bound (vx <= 2.5) and the x <= 9 wall active; their
# velocities avoid the stop policy's clip kink (vx = 1.0 would hit v_eps exactly at a step boundary)
STATES = sample_states(11, 6) + [np.array([-3.8, -2.0, 2.4113, 0.0]), np.array([7.5, 0.0, 1.0137, 0.0])]
PLANS = [None, np.array([[0.4, -0.1], [0.1, 0.3], [-0.5, 0.2]])]


@pytest.mark.parametrize("plan_id", [0, 1])
def test_H_and_rollouts_match_numpy(filt, plan_id):
    plan = PLANS[plan_id]
    snap = make_snapshot(OBSTACLES, max_obstacles=5)
    u_nom = np.array([0.35, -0.2])
    for x in STATES:
        _, info = filt.step(x, snap, u_nom, plan)
        for i, entry in enumerate(LIBRARY):
            H, xs, _ = np_rollout(entry, x, filt.spec.integrator, u_nom, plan, OBSTACLES, filt.spec.policy_hold)
            assert abs(info.H[i] - H) <= 1e-9, (entry["name"], x, info.H[i], H)
            np.testing.assert_allclose(info.rollouts[i], xs, atol=1e-10, rtol=0)
            np.testing.assert_allclose(info.u_policy[i], np_policy(entry, x, 0, u_nom, plan), atol=1e-15)


def test_gradient_matches_central_differences(filt):
    snap = make_snapshot(OBSTACLES, max_obstacles=5)
    u_nom = np.array([0.35, -0.2])
    eps = 1e-6
    checked = total = 0
    for x in STATES:
        _, info = filt.step(x, snap, u_nom)
        for i, entry in enumerate(LIBRARY):
            total += 1
            _, _, active = np_rollout(entry, x, filt.spec.integrator, u_nom, None, OBSTACLES, filt.spec.policy_hold)
            fd = np.zeros(4)
            smooth = True
            for j in range(4):
                e = np.zeros(4)
                e[j] = eps
                Hp, _, ap = np_rollout(entry, x + e, filt.spec.integrator, u_nom, None, OBSTACLES, filt.spec.policy_hold)
                Hm, _, am = np_rollout(entry, x - e, filt.spec.integrator, u_nom, None, OBSTACLES, filt.spec.policy_hold)
                smooth &= ap == active and am == active
                fd[j] = (Hp - Hm) / (2 * eps)
            if not smooth:          # the active sample/constraint switches: H has a kink here
                continue
            checked += 1
            np.testing.assert_allclose(info.grad_H[i], fd, atol=2e-6 * (1 + np.abs(fd).max()), rtol=0,
                                       err_msg=f"{entry['name']} at {x}")
    assert checked >= 0.8 * total, (checked, total)


def test_value_and_gradient_direct():
    """rollout.value_and_gradient called directly (go_to_goal, RK4) against NumPy and FD."""
    model = double_integrator(A_MAX)
    entry = LIBRARY[4]
    params = {k: jnp.asarray(v, float) for k, v in dict(entry["params"], kd=1.0).items()}
    lo, hi = jnp.asarray(model.u_min, float), jnp.asarray(model.u_max, float)
    ctx = PolicyContext(lo, hi, jnp.zeros(2), jnp.zeros((1, 2)), jnp.asarray(1))
    snap = make_snapshot(OBSTACLES, max_obstacles=5)
    cp = make_constraint_params(4, ROBOT_R, HALFPLANES,
                                state_upper=[np.inf if v is None else v for v in STATE_UPPER])
    fn = POLICY_TYPES["go_to_goal"].fn
    vg = jax.jit(lambda x: rollout_mod.value_and_gradient(model, fn, params, x, default_env(), ctx, snap, cp,
                                                          DT, STEPS, "rk4"))
    for x in STATES[:3]:
        H, grad, xs, u0 = vg(jnp.asarray(x))
        H_ref, xs_ref, active = np_rollout(entry, x, "rk4", None, None, OBSTACLES)
        assert abs(float(H) - H_ref) <= 1e-9
        np.testing.assert_allclose(np.asarray(xs), xs_ref, atol=1e-10, rtol=0)
        np.testing.assert_allclose(np.asarray(u0), np_policy(entry, x, 0, None, None), atol=1e-15)
        fd = np.zeros(4)
        for j in range(4):
            e = np.zeros(4)
            e[j] = 1e-6
            Hp, _, ap = np_rollout(entry, x + e, "rk4", None, None, OBSTACLES)
            Hm, _, am = np_rollout(entry, x - e, "rk4", None, None, OBSTACLES)
            assert ap == active and am == active
            fd[j] = (Hp - Hm) / 2e-6
        np.testing.assert_allclose(np.asarray(grad), fd, atol=2e-6 * (1 + np.abs(fd).max()), rtol=0)


def test_unknown_integrator_in_integrate_step_raises():
    model = double_integrator(A_MAX)
    with pytest.raises(ValueError, match="integrator"):
        rollout_mod.integrate_step(model, lambda z, k: jnp.zeros(2), jnp.zeros(4), 0, default_env(), DT, "midpoint")


# ---------------------------------------------------------------- sampled-data condition (cbf_condition: sampled)
def np_held_first(entry, x0, u_first, u_nom, plan, obstacles):
    """NumPy: u_first held over the first step (RK4, unclipped), the policy (ZOH) after it, STEPS + 1
    steps; returns H_next = min over samples 1..STEPS+1 and whether the minimiser is unique."""
    x = np.asarray(x0, float)
    terms = []
    for k in range(STEPS + 1):
        u_step = np.asarray(u_first, float) if k == 0 else np_policy(entry, x, k, u_nom, plan)
        f = lambda z: np_xdot(z, u_step)                   # noqa: E731
        k1 = f(x)
        k2 = f(x + 0.5 * DT * k1)
        k3 = f(x + 0.5 * DT * k2)
        k4 = f(x + DT * k3)
        x = x + DT / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)
        terms.append(np_h_terms(x, (k + 1) * DT, obstacles))
    terms = np.array(terms)
    return float(terms.min()), int(np.argmin(terms))


@pytest.fixture(scope="module")
def sampled_filt():
    return build_filter(dict(config("rk4"), gradient="lie", cbf_condition="sampled"))


@pytest.mark.parametrize("plan_id", [0, 1])
def test_sampled_condition_matches_numpy_held_step(sampled_filt, plan_id):
    """H, and H_next(u) = H + dt (L_f H + L_g H u) exactly at u = pi(x), never above the true
    H_next(u_nom), and (where the secant did not tilt it) to first order around pi(x) (central
    differences in the held input), with moving obstacles advancing over the step."""
    plan = PLANS[plan_id]
    snap = make_snapshot(OBSTACLES, max_obstacles=5)
    u_nom = np.array([0.35, -0.2])
    checked = total = tilted = 0
    for x in STATES:
        _, info = sampled_filt.step(x, snap, u_nom, plan)
        for i, entry in enumerate(LIBRARY):
            H, _, _ = np_rollout(entry, x, "rk4", u_nom, plan, OBSTACLES)
            assert abs(info.H[i] - H) <= 1e-9
            u_pi = np_policy(entry, x, 0, u_nom, plan)
            H_next, active = np_held_first(entry, x, u_pi, u_nom, plan, OBSTACLES)
            predicted = info.H[i] + DT * (info.LfH[i] + info.LgH[i] @ u_pi)
            assert abs(predicted - H_next) <= 1e-9, (entry["name"], x, predicted, H_next)
            # secant check at the nominal: the linear model never over-predicts H_next(u_nom)
            H_nom, _ = np_held_first(entry, x, u_nom, u_nom, plan, OBSTACLES)
            pred_nom = info.H[i] + DT * (info.LfH[i] + info.LgH[i] @ u_nom)
            assert pred_nom <= H_nom + 1e-9, (entry["name"], x, pred_nom, H_nom)
            if pred_nom >= H_nom - 1e-9:
                tilted += 1       # exact at both ends: the gradient was tilted (or already exact)
                continue
            total += 1
            fd, smooth = np.zeros(2), True
            for j in range(2):
                e = np.zeros(2)
                e[j] = 1e-6
                Hp, ap = np_held_first(entry, x, u_pi + e, u_nom, plan, OBSTACLES)
                Hm, am = np_held_first(entry, x, u_pi - e, u_nom, plan, OBSTACLES)
                smooth &= ap == active and am == active
                fd[j] = (Hp - Hm) / 2e-6
            if smooth:
                checked += 1
                np.testing.assert_allclose(DT * info.LgH[i], fd, atol=1e-7 * (1 + np.abs(fd).max()), rtol=0)
    assert checked >= 0.8 * total and checked >= 10, (checked, total, tilted)


def test_sampled_condition_config_errors():
    from plcbf_ros.config import ConfigError

    with pytest.raises(ConfigError, match="alpha"):
        build_filter(dict(config("rk4"), gradient="lie", cbf_condition="sampled", alpha=25.0))   # alpha dt > 1
    with pytest.raises(ConfigError, match="gradient"):
        build_filter(dict(config("rk4"), cbf_condition="sampled"))                                # gradient forward
    with pytest.raises(ConfigError, match="cbf_condition"):
        build_filter(dict(config("rk4"), gradient="lie", cbf_condition="discrete-ish"))
