"""The highway filter (config/highway.yaml) against the independent NumPy reference highway_reference.py.

For a few dozen seeded states (obstacles ahead, static and moving, crossing ones, road edges, the
loss-of-control bounds, ice / dry friction, slow and fast, with and without the MPCC's plan):
  * the vehicle's drift (eqs. 23-25), also beyond 90 deg of front slip;
  * the rollouts of every policy (RK2, inputs held), the policies' inputs, H_T per policy and the
    certified set (eq. 9, 12);
  * the shipped sampled condition: H_next, dH_next/du by finite differences, the secant tilt, L_f H and b;
  * gradient 'reverse' (continuous condition): grad_x H_T and dH_T/dt by finite differences, L_g H, L_f H;
  * the admissible volumes, the selection and the QP (box, CBF row, optimality) on rows built from the
    finite differences;
  * barrier_margin, state_lower / state_upper and a tilted half-plane set through load_filter's overrides.
The library is imported only to get the values under test.
"""
import math

import numpy as np
import pytest

from plcbf_ros.config import load_filter
from plcbf_ros.core.snapshot import make_snapshot

import highway_reference as R

DT = R.HighwayConfig.from_yaml().dt


# ---------------------------------------------------------------------------------------- seeded states
def _cases(seed: int = 0) -> list:
    """(label, x (8,), mu, obstacles (K, 7), u_nom (2,), plan (30, 2) or None) for 32 states.

    The slow ones do not come to rest within the horizon: at rest the predicted yaw rate and sideslip are
    numerically unstable (test_standstill_*)."""
    rng = np.random.default_rng(seed)

    def car(px, py, V, psi=0.0, r=0.0, beta=0.0, delta=0.0, tau=0.0):
        return np.array([px, py, psi, r, beta, V, delta, tau], float)

    def small():
        return dict(psi=rng.uniform(-0.03, 0.03), r=rng.uniform(-0.05, 0.05), beta=rng.uniform(-0.02, 0.02),
                    delta=rng.uniform(-0.03, 0.03), tau=rng.uniform(-1500, 1500))

    def u_nom():
        return rng.uniform(1.1 * R.U_LO, 1.1 * R.U_HI)       # some outside the box (the filter clips)

    def obs(px, py, vx=0.0, vy=0.0, radius=2.0):
        return [px, py, 0.0, vx, vy, 0.0, radius]

    mus = (1.0, 0.25, 0.5)
    out = []
    for i in range(8):      # an obstacle ahead in the lane (static or a slower car), another in the next lane
        mu = mus[i % 3]
        V = rng.uniform(11, 17) if mu == 1.0 else rng.uniform(6, 14)
        lane = (-4.0, 0.0, 4.0)[i % 3]
        px = rng.uniform(45, 70)
        o = [obs(px + rng.uniform(12, 35), lane, vx=rng.uniform(2, 6) if i % 2 else 0.0),
             obs(px + rng.uniform(5, 30), lane + (4.0 if lane < 4 else -4.0), vx=rng.uniform(0, 3))]
        out.append(("obstacle ahead", car(px, lane + rng.uniform(-0.5, 0.5), V, **small()), mu, np.array(o), u_nom(),
                    None))
    for i in range(3):      # an obstacle crossing the road
        px = rng.uniform(40, 60)
        o = [obs(px + rng.uniform(15, 25), (-6.0, 6.0)[i % 2], vy=(3.0, -3.0)[i % 2] * rng.uniform(0.5, 1.2))]
        out.append(("crossing", car(px, rng.uniform(-0.5, 0.5), rng.uniform(11, 15), **small()), mus[i], np.array(o),
                    u_nom(), None))
    for i in range(6):      # near a road edge, heading out
        s, mu = (1.0 if i % 2 else -1.0), mus[i % 3]
        V = rng.uniform(11, 15) if mu == 1.0 else rng.uniform(6, 14)
        x = car(rng.uniform(20, 60), s * rng.uniform(4.3, 4.9), V, psi=s * rng.uniform(0.0, 0.06),
                r=s * rng.uniform(0, 0.05), delta=s * rng.uniform(0, 0.03), tau=rng.uniform(-1000, 1000))
        o = np.array([obs(x[0] + rng.uniform(15, 30), 0.0)] if i < 3 else np.zeros((0, 7)))
        out.append(("road edge", x, mu, o, u_nom(), None))
    for i in range(4):      # near the loss-of-control bounds |r| <= 2 rad/s, |beta| <= 45 deg
        s = 1.0 if i % 2 else -1.0
        kw = dict(r=s * rng.uniform(1.2, 1.7)) if i < 2 else dict(beta=s * rng.uniform(0.45, 0.65))
        x = car(rng.uniform(20, 60), rng.uniform(-1, 1), rng.uniform(11, 15), **kw)
        out.append(("state bound", x, 1.0, np.array([obs(x[0] + 25, 0.0)]), u_nom(), None))
    for V, mu, lane in ((4.0, 0.25, -4.0), (5.0, 0.25, 0.0), (6.0, 0.5, 4.0), (8.0, 0.5, 0.0)):   # slow
        x = car(rng.uniform(20, 60), lane, V, **small())
        out.append(("slow", x, mu, np.array([obs(x[0] + rng.uniform(6, 15), lane)]), u_nom(), None))
    for i in range(3):      # fast (V_max = 20)
        x = car(rng.uniform(20, 60), rng.uniform(-0.5, 0.5), rng.uniform(17, 19.5), **small())
        out.append(("fast", x, mus[i], np.array([obs(x[0] + rng.uniform(30, 50), 0.0)]), u_nom(), None))
    for i in range(4):      # the MPCC's plan (30 rows): the nominal policy applies it open loop
        x = car(rng.uniform(40, 60), rng.uniform(-0.5, 0.5), rng.uniform(11, 15), **small())
        t = np.arange(30) * DT
        plan = np.stack([0.3 * np.sin(rng.uniform(1, 3) * t + rng.uniform(0, 6)),
                         rng.uniform(-3000, 3000) * np.cos(t)], 1)
        o = np.array([obs(x[0] + rng.uniform(15, 30), 0.0)])
        out.append(("plan", x, mus[i % 3], o, plan[0] if i % 2 else u_nom(), plan))      # u_nom = plan[0]: no change
    return out


CASES = _cases()


def _run(filt, cfg, cases, continuous=False):
    """[(case, u, info, reference values)] for each case."""
    out = []
    for case in cases:
        _, x, mu, obstacles, u_nom, plan = case
        u, info = filt.step(x, make_snapshot(obstacles, mu, filt.spec.max_obstacles), u_nom, plan)
        ref = (R.state_gradient_values(cfg, x, mu, obstacles, plan) if continuous
               else R.held_step_values(cfg, x, u_nom, mu, obstacles, plan))
        out.append((case, u, info, ref))
    return out


@pytest.fixture(scope="module")
def shipped():
    """(filter, reference config, results): config/highway.yaml as shipped (sampled condition, gradient lie)."""
    cfg = R.HighwayConfig.from_yaml()
    filt = load_filter(R.CONFIG)
    assert filt.spec.cbf_condition == cfg.cbf_condition == "sampled" and filt.spec.gradient == "lie"
    return filt, cfg, _run(filt, cfg, CASES)


@pytest.fixture(scope="module")
def reverse():
    """The same file with the continuous condition and gradient 'reverse' (the full grad_x H_T)."""
    over = {"cbf_condition": "continuous", "gradient": "reverse"}
    cfg = R.HighwayConfig.from_yaml(over)
    filt = load_filter(R.CONFIG, overrides=over)
    return filt, cfg, _run(filt, cfg, CASES[::2], continuous=True)      # 16 states: 16 x 33 rollouts each


RICH = {"library_file": "highway_library_rich.yaml"}


@pytest.fixture(scope="module")
def rich():
    """config/highway_library_rich.yaml (the paper's four policies and two-stage swerves, whose stage switches
    inside the horizon) on every third state."""
    cfg = R.HighwayConfig.from_yaml(RICH)
    filt = load_filter(R.CONFIG, overrides=RICH)
    assert sum(p.type == "swerve" for p in cfg.policies) >= 6 and filt.policy_names == tuple(p.name for p in cfg.policies)
    return filt, cfg, _run(filt, cfg, CASES[::3])


# Overrides: a QP margin of 0.3, |psi| <= 0.25 rad and V <= 12.5 m/s besides the shipped bounds, and the lower
# road edge given with a z component ([0, 1, 0.5, off]: scaled to a unit normal and read at z = 0, it keeps
# py >= (off / |n| + r) = -4.64 m; read with the planar normal only it would be -5.38 m).
BOUND_LO = [-1e9, -1e9, -0.25, -2.0, -0.7853981633974483, -1e9, -1e9, -1e9]
BOUND_HI = [1e9, 1e9, 0.25, 2.0, 0.7853981633974483, 12.5, 1e9, 1e9]
OVERRIDES = {"barrier_margin": 0.3, "state_lower": BOUND_LO, "state_upper": BOUND_HI,
             "halfplanes": [0.0, 1.0, 0.5, -6.6 * math.sqrt(1.25) + 0.4, 0.0, -1.0, 0.0, -6.6]}


@pytest.fixture(scope="module")
def overridden(shipped):
    """load_filter with OVERRIDES. Only traced parameters change (FilterParams: the same shapes as shipped),
    so its parameters run in the shipped filter's compiled step (the library's documented parameter swap;
    the static spec is checked equal), which saves a compilation; the shipped ones are restored."""
    filt, _, _ = shipped
    cfg = R.HighwayConfig.from_yaml(OVERRIDES)
    over = load_filter(R.CONFIG, overrides=OVERRIDES)
    for key in ("horizon_steps", "dt", "integrator", "max_obstacles", "max_plan", "max_path", "unroll", "qp_backend",
                "gradient", "policy_hold", "cbf_condition", "tangent_layout", "verify_step", "rollout_output"):
        assert getattr(over.spec, key) == getattr(filt.spec, key), key
    assert over.policy_names == filt.policy_names
    cases = [c for c in CASES if c[0] in ("road edge", "fast", "obstacle ahead")][::2]
    saved = filt.params
    try:
        filt.params = over.params
        size = filt._pure._cache_size()
        results = _run(filt, cfg, cases)
        assert filt._pure._cache_size() == size
    finally:
        filt.params = saved
    return over, cfg, results


# ---------------------------------------------------------------------------------------- tolerances
# Rollouts: the same float64 operations in another order (XLA fuses and reassociates): ~1e-14 relative per
# step; 1e-9 of each state's scale leaves room for 60 steps of growth and is far below any physical effect.
ROLLOUT_ATOL = 1e-9
# H_T: distances of ~1-30 m (slacks of ~1 rad/s and rad for the bounds) from those rollouts.
H_ATOL = 1e-9


def derivative_atol(fd, H, extra=0.0):
    """Tolerance on a derivative against the finite differences of H with steps h: 1e-6 relative (their
    O(h^2) truncation with h ~ 1e-5 of each scale) plus 1e-11 (1 + |H|) / h (rounding: the largest seen on
    these states is 1.3e-14 (1 + |H|) / h). Half the smallest kink the reference detects
    (highway_reference.kink_threshold) is below it, so a kink too small to be flagged cannot fail a check.
    On the held input that is ~1e-6 (1 + |H|) on d/d delta_dot (derivatives 0.01 .. 1) and ~1e-10 (1 + |H|)
    on d/d tau_dot (1e-7 .. 1e-3)."""
    return 1e-6 * np.abs(fd.central) + 1e-11 * (1.0 + np.abs(np.asarray(H)))[:, None] / fd.steps + extra


def resolved(fd, value, H, extra=0.0):
    """(derivative, ok, atol, refined): ``value`` (P, d) against the differences fd (Differences.resolve),
    and where that fails against differences with 8x smaller steps (rollouts so curved, e.g. a car spinning
    while it brakes on ice, or a kink so close that h is too coarse); atol: the tolerance that applied;
    refined: how many entries needed the finer steps."""
    atol = derivative_atol(fd, H, extra)
    ref, ok = fd.resolve(value, atol)
    if ok.all():
        return ref, ok, atol, 0
    fine = fd.finer()
    atol_f = derivative_atol(fine, H, extra)
    ref_f, ok_f = fine.resolve(value, atol_f)
    return np.where(ok, ref, ref_f), ok | ok_f, np.where(ok, atol, atol_f), int(np.sum(~ok))


# ---------------------------------------------------------------------------------------- constants, model
def test_reference_constants_are_the_documented_ones(shipped):
    """The reference's vehicle constants (parameters.md) and policy gains are what the library uses: were
    one changed in the library, the reference would have to follow."""
    from plcbf_ros.core.registry import POLICY_TYPES
    from plcbf_ros.models.vehicle import VehicleParams

    filt, cfg, _ = shipped
    p = VehicleParams()
    for key, value in R.VEHICLE.items():
        assert getattr(p, key) == pytest.approx(value, rel=1e-15), key
    for type_name, defaults in R.POLICY_DEFAULTS.items():
        assert POLICY_TYPES[type_name].defaults == pytest.approx(defaults), type_name
    assert filt.policy_names == tuple(pol.name for pol in cfg.policies)
    np.testing.assert_array_equal(np.asarray(filt.params.alphas), cfg.alphas)
    assert (filt.spec.dt, filt.spec.horizon_steps, filt.spec.integrator) == (cfg.dt, cfg.steps, cfg.integrator)
    np.testing.assert_array_equal(np.asarray(filt.params.u_max), R.U_HI)


def _drift_states(rng, n):
    """Random states: moderate ones, spun-out ones (|beta| up to 85 deg, |r| up to 3 rad/s: front slip
    beyond 90 deg), and low speeds (V in [0, 1.5], where V_s differs most from V)."""
    out = []
    for i in range(n):
        kind = i % 3
        spin = kind == 1
        out.append(np.array([rng.uniform(0, 100), rng.uniform(-6, 6), rng.uniform(-0.5, 0.5),
                             rng.uniform(-3, 3) if spin else rng.uniform(-0.5, 0.5),
                             rng.uniform(-1.48, 1.48) if spin else rng.uniform(-0.3, 0.3),
                             rng.uniform(0, 1.5) if kind == 2 else rng.uniform(2, 20),
                             rng.uniform(-1, 1) * R.VEHICLE["delta_max"], rng.uniform(-1, 1) * R.VEHICLE["tau_max"]]))
    return np.array(out)


def test_vehicle_drift_matches_eqs_23_to_25():
    """f(x) of the library's vehicle model equals eqs. 23-25 written in the slip angle (the reference), on
    moderate, spun-out and slow states, dry and on ice. Relative 1e-12: the same formulas up to the
    library's tan(alpha) rewriting (one division and one tan apart)."""
    import jax
    import jax.numpy as jnp

    from plcbf_ros.models import Env
    from plcbf_ros.models.vehicle import vehicle

    model = vehicle()
    f = jax.jit(jax.vmap(lambda x, mu: model.f(x, Env(mu=mu)), in_axes=(0, None)))
    X = _drift_states(np.random.default_rng(7), 600)
    front_beyond_90 = 0
    for mu in (1.0, 0.25):
        lib = np.asarray(f(jnp.asarray(X), mu))
        ref = R.drift(X, mu)
        np.testing.assert_allclose(lib, ref, rtol=1e-12, atol=1e-9)
        Vs = 0.5 * (X[:, 5] + np.sqrt(X[:, 5] ** 2 + 4.0 * R.VEHICLE["v0"] ** 2))
        alpha_f = np.arctan((Vs * np.sin(X[:, 4]) + R.VEHICLE["a"] * X[:, 3]) / (Vs * np.cos(X[:, 4]))) - X[:, 6]
        front_beyond_90 += int(np.sum(np.abs(alpha_f) > math.pi / 2))
    assert front_beyond_90 >= 10, front_beyond_90          # the saturated, beyond-90-deg branch was exercised


# ---------------------------------------------------------------------------------------- rollouts, H_T, certified set
def test_rollouts_and_policy_inputs(shipped):
    """Every policy's rollout (N + 1 states, RK2 with the input held) and pi(x0) equal the reference."""
    _, _, results = shipped
    for (label, x, *_), _, info, ref in results:
        scale = 1.0 + np.abs(ref["rollouts"]).max(axis=(0, 1))          # per state: m, rad, m/s, N m
        err = np.abs(info.rollouts - ref["rollouts"]).max(axis=(0, 1))
        assert np.all(err <= ROLLOUT_ATOL * scale), (label, dict(zip(R.STATE_NAMES, err)))
        np.testing.assert_allclose(info.u_policy, ref["pi"], rtol=0, atol=1e-12 * R.U_HI.max(), err_msg=label)


def test_rich_library_rollouts_inputs_and_values(rich):
    """The swerve policies (two stages by the rollout step) of the rich library: rollouts, pi(x0) and H_T."""
    _, cfg, results = rich
    assert len(results) >= 10 and any(p.params["switch_step"] < cfg.steps for p in cfg.policies if p.type == "swerve")
    for (label, x, *_), _, info, ref in results:
        scale = 1.0 + np.abs(ref["rollouts"]).max(axis=(0, 1))
        err = np.abs(info.rollouts - ref["rollouts"]).max(axis=(0, 1))
        assert np.all(err <= ROLLOUT_ATOL * scale), (label, dict(zip(R.STATE_NAMES, err)))
        np.testing.assert_allclose(info.u_policy, ref["pi"], rtol=0, atol=1e-12 * R.U_HI.max(), err_msg=label)
        np.testing.assert_allclose(info.H, ref["H"], rtol=0, atol=H_ATOL, err_msg=label)


def test_values_and_certified_set(shipped):
    """H_T per policy (eq. 9) and the certified set {H_T > 0} (eq. 12); both signs occur, and every
    constraint type (obstacle, road edge, state bound) is the active one somewhere."""
    _, cfg, results = shipped
    certified = uncertified = 0
    active_kinds = set()
    for (label, x, mu, obstacles, u_nom, plan), _, info, ref in results:
        np.testing.assert_allclose(info.H, ref["H"], rtol=0, atol=H_ATOL, err_msg=label)
        clear = np.abs(ref["H"]) > 1e-6
        np.testing.assert_array_equal(info.safe[clear], ref["H"][clear] > 0, err_msg=label)
        certified += int(np.sum(info.safe))
        uncertified += int(np.sum(~info.safe))
        M, K = len(obstacles), len(cfg.halfplanes)
        terms = R.constraint_terms(cfg, ref["rollouts"], np.arange(cfg.steps + 1) * cfg.dt, obstacles)
        j = np.argmin(terms.reshape(len(terms), -1), axis=1) % terms.shape[-1]
        active_kinds |= {"obstacle" if k < M else "road edge" if k < M + K else "state bound" for k in j}
    assert certified >= 30 and uncertified >= 30, (certified, uncertified)
    assert active_kinds == {"obstacle", "road edge", "state bound"}


# ---------------------------------------------------------------------------------------- sampled condition
def _library_step_derivative(lib, ref, fd, tilted):
    """The library's dH_next/du (P, 2) recovered from its L_g H dt and checked against the differences
    (NaN rows where it fails, also with 8x finer steps). A tilted row keeps dH_next's part across
    d = clip(u_nom) - pi and takes the secant along d, so the library's dH_next is lib + s d for an unknown
    s: accepted if some s puts every component within tolerance of the central difference (or of the
    interval between the one-sided ones at a kink); an untilted row needs s = 0. Returns that derivative
    (clipped into the interval at kinks), the tolerance that applied and the rows that needed finer steps."""
    out, atol = _step_derivative_within(lib, ref, fd, tilted)
    bad = np.isnan(out[:, 0])
    if bad.any():
        fine, atol_f = _step_derivative_within(lib, ref, fd.finer(), tilted)
        out[bad], atol[bad] = fine[bad], atol_f[bad]
    return out, atol, int(np.sum(bad))


def _step_derivative_within(lib, ref, fd, tilted):
    """_library_step_derivative for one set of differences: (derivative or NaN rows, tolerance)."""
    atol = derivative_atol(fd, ref["H"])
    d = ref["u_check"][None] - ref["pi"]
    lo = np.where(fd.kink, np.minimum(fd.forward, fd.backward), fd.central) - atol
    hi = np.where(fd.kink, np.maximum(fd.forward, fd.backward), fd.central) + atol
    out = np.full_like(lib, np.nan)
    for i in range(len(lib)):
        s_lo, s_hi = (-np.inf, np.inf) if tilted[i] else (0.0, 0.0)
        feasible = True
        for j in range(lib.shape[1]):
            if abs(d[i, j]) > 1e-300 and tilted[i]:
                s1, s2 = (lo[i, j] - lib[i, j]) / d[i, j], (hi[i, j] - lib[i, j]) / d[i, j]
                s_lo, s_hi = max(s_lo, min(s1, s2)), min(s_hi, max(s1, s2))
            else:
                feasible &= lo[i, j] <= lib[i, j] <= hi[i, j]
        if feasible and s_lo <= s_hi:
            s_c = np.sum((fd.central[i] - lib[i]) * d[i]) / max(np.sum(d[i] * d[i]), 1e-300) if tilted[i] else 0.0
            raw = lib[i] + np.clip(s_c, s_lo, s_hi) * d[i]
            out[i] = np.where(fd.kink[i], np.clip(raw, lo[i] + atol[i], hi[i] - atol[i]), fd.central[i])
    return out, atol


def _sampled_rows_checked(cfg, results):
    """Per case the reference rows (a, L_f H, b) built from finite differences of H_next, after checking the
    library's: H_next(pi) exactly, never above H_next(u_nom), dH_next/du against the differences (at a kink:
    within the one-sided ones), a and L_f H against the rebuilt rows. Returns (rows per case, counts of the
    components checked, at a kink, that needed finer steps, of tilted rows)."""
    out, counts = [], dict(checked=0, kinks=0, refined=0, tilted=0)
    for (label, *_), _, info, ref in results:
        # the row is exact at the policy's own input: H + dt (L_f H + L_g H . pi) = H_next(pi)
        np.testing.assert_allclose(info.H + DT * (info.LfH + np.sum(info.LgH * ref["pi"], axis=1)), ref["H_next"],
                                   rtol=0, atol=H_ATOL, err_msg=label)
        # and never above the exact H_next(u_nom) (the secant tilt)
        pred_nom = info.H + DT * (info.LfH + info.LgH @ ref["u_check"])
        assert np.all(pred_nom <= ref["H_next_nom"] + H_ATOL), (label, pred_nom, ref["H_next_nom"])
        fd = ref["fd"]
        tilted = R.sampled_rows(cfg, ref, fd.central)["tilted"]
        dH, atol, refined = _library_step_derivative(info.LgH * DT, ref, fd, tilted)
        assert np.all(np.isfinite(dH)), (label, info.LgH * DT, fd.central, fd.forward, fd.backward)
        rows = R.sampled_rows(cfg, ref, dH)
        a_tol = 2 * atol / DT + 1e-12        # 2: the tilt moves by at most the error of dH_next . d / |d|
        np.testing.assert_allclose(info.LgH, rows["a"], rtol=0, atol=a_tol.max(), err_msg=label)
        np.testing.assert_allclose(info.LfH, rows["lfh"], rtol=0, atol=np.max(np.sum(a_tol * np.abs(ref["pi"]), 1))
                                   + 1e-9, err_msg=label)
        out.append(dict(rows, a_tol=a_tol))
        counts["checked"] += dH.size
        counts["kinks"] += int(np.sum(fd.kink))
        counts["refined"] += refined
        counts["tilted"] += int(np.sum(rows["tilted"]))
    return out, counts


def test_sampled_condition_rows(shipped):
    """The shipped condition: H_next(u) = H + dt (L_f H + L_g H . u) is exact at pi(x), not above the exact
    H_next(u_nom), and L_g H = dH_next/du / dt (central differences of the NumPy held step, or within the
    one-sided ones where the rollout sits on a clip's kink), with the secant tilt where it applies."""
    _, cfg, results = shipped
    _, counts = _sampled_rows_checked(cfg, results)
    n = counts["checked"]
    assert n == 2 * len(CASES) * len(cfg.policies)
    rows = n // 2
    assert counts["kinks"] + counts["refined"] <= n // 4, counts             # mostly plain central differences
    assert 10 <= counts["tilted"] <= rows - 10, counts                         # both kinds of rows are checked


# ---------------------------------------------------------------------------------------- volume, selection, QP
def _volume_atol(row_a, a_tol, lfh_tol):
    """How far the admissible fraction can move when a moves by a_tol and b by lfh_tol: the line
    a . u = b shifts by (|da| |u|max + db) / |a| across a box whose extent along a is sum |a_j| w_j."""
    w = R.U_HI - R.U_LO
    spread = np.sum(np.abs(row_a) * w, axis=-1)
    shift = np.sum(a_tol * np.maximum(np.abs(R.U_LO), R.U_HI), axis=-1) + lfh_tol
    return 2.0 * shift / np.maximum(spread, 1e-300) + 1e-9


def _check_volumes_selection_qp(cfg, results, rows):
    """Eq. 12 and 13 against the reference rows: volumes of the certified policies, the selection, and the
    QP's command (inside the box, meets the reference row, as close to u_nom as the exact 2-D optimum).
    Returns (QPs that changed the command, ambiguous selections)."""
    active = ambiguous = 0
    for ((label, x, mu, obstacles, u_nom, plan), u, info, ref), row in zip(results, rows):
        H = ref["H"]
        a_tol = row["a_tol"]
        lfh_tol = np.sum(a_tol * np.maximum(np.abs(R.U_LO), R.U_HI), axis=-1) + 1e-9
        vol_ref = np.array([R.admissible_fraction(a, b) if h > 0 else 0.0 for a, b, h in zip(row["a"], row["b"], H)])
        vol_tol = _volume_atol(row["a"], a_tol, lfh_tol)
        np.testing.assert_allclose(info.volume, vol_ref, rtol=0, atol=vol_tol.max(), err_msg=label)
        sel = int(info.selected)
        ref_sel = R.select(H, vol_ref)
        if sel != ref_sel:          # near-tie in volume within the tolerance: either is a valid argmax
            ambiguous += 1
            assert H[sel] > 0 and vol_ref[sel] >= vol_ref[ref_sel] - vol_tol[sel] - vol_tol[ref_sel], label
        a, b = row["a"][sel], row["b"][sel]
        u_ref, feasible = R.solve_qp(u_nom, a, b)
        assert np.all(u >= R.U_LO - 1e-12) and np.all(u <= R.U_HI + 1e-12), (label, u)
        if not feasible:
            assert int(info.status) == 2 and not info.qp_feasible, label          # QP_INFEASIBLE: pi_sel applied
            np.testing.assert_allclose(u, ref["pi"][sel], rtol=0, atol=1e-12 * R.U_HI.max())
            continue
        assert info.qp_feasible, label
        # the CBF row: a . u >= b up to the rows' own tolerance
        assert a @ u >= b - (a_tol[sel] @ np.abs(u) + lfh_tol[sel]) - 1e-9, (label, a @ u - b)
        # optimal: as close to u_nom as the exact optimum (up to the rows' tolerance, in input units)
        u_tol = (a_tol[sel] @ np.abs(u) + lfh_tol[sel]) / max(np.linalg.norm(a), 1e-300) + 1e-9 * R.U_HI
        assert np.all(np.abs(u - u_ref) <= np.maximum(u_tol, 1e-7 * R.U_HI)), (label, u, u_ref, u_tol)
        active += int(np.linalg.norm(u - np.clip(u_nom, R.U_LO, R.U_HI)) > 1e-9)
    return active, ambiguous


def test_volumes_selection_and_qp(shipped):
    """Volumes (eq. 12, exact polygon areas), selection and the QP (eq. 13, exact 2-D optimum) of the shipped
    filter on the reference rows; the QP changed the command in several states."""
    _, cfg, results = shipped
    rows, _ = _sampled_rows_checked(cfg, results)
    active, ambiguous = _check_volumes_selection_qp(cfg, results, rows)
    assert active >= 5 and ambiguous <= 2, (active, ambiguous)


# ---------------------------------------------------------------------------------------- gradient 'reverse'
def _continuous_rows_checked(cfg, results):
    """grad_x H_T (gradient 'reverse') against finite differences in the state, dH/dt = L_f H - grad H . f
    against differences in the snapshot clock, L_g H = g^T grad H; returns the rows rebuilt from the
    differences and counts (components checked, at a kink, needing finer steps, nonzero dH/dt)."""
    out, counts = [], dict(checked=0, kinks=0, refined=0, moving=0)
    for (label, x, mu, obstacles, u_nom, plan), _, info, ref in results:
        np.testing.assert_allclose(info.H, ref["H"], rtol=0, atol=H_ATOL, err_msg=label)
        grad, ok, atol, refined = resolved(ref["fd_x"], info.grad_H, ref["H"])
        assert np.all(ok), (label, np.argwhere(~ok), info.grad_H[~ok], ref["fd_x"].central[~ok])
        f = R.drift(x, mu)
        # the library's dH/dt: L_f H - grad H . f, with the reference's f (1e-12 relative to the library's)
        f_err = (1e-12 * np.abs(info.grad_H) @ np.abs(f))[:, None]
        dHdt, ok_t, t_atol, refined_t = resolved(ref["fd_t"], (info.LfH - info.grad_H @ f)[:, None], ref["H"], f_err)
        assert np.all(ok_t), (label, info.LfH - info.grad_H @ f, ref["fd_t"].central[:, 0])
        rows = R.continuous_rows(cfg, ref["H"], x, mu, grad, dHdt[:, 0])
        a_tol = atol[:, 6:8]
        np.testing.assert_allclose(info.LgH, rows["a"], rtol=0, atol=a_tol.max(), err_msg=label)
        lfh_tol = atol @ np.abs(f) + t_atol[:, 0]
        np.testing.assert_allclose(info.LfH, rows["lfh"], rtol=0, atol=lfh_tol.max(), err_msg=label)
        out.append(dict(rows, a_tol=a_tol))
        counts["checked"] += grad.size
        counts["kinks"] += int(np.sum(ref["fd_x"].kink))
        counts["refined"] += refined + refined_t
        counts["moving"] += int(np.sum(np.abs(dHdt) > 1e-3))
    return out, counts


def test_reverse_gradient(reverse):
    """gradient 'reverse': grad_x H_T per policy against central differences of the NumPy H_T in each of
    the 8 states (within the one-sided ones at a kink), the moving obstacles' dH_T/dt against differences in
    the snapshot clock, and the rows L_g H = g^T grad H, L_f H = grad H . f + dH/dt."""
    _, cfg, results = reverse
    _, counts = _continuous_rows_checked(cfg, results)
    n = counts["checked"]
    assert n == 8 * len(results) * len(cfg.policies)
    assert counts["kinks"] + counts["refined"] <= n // 8 and counts["moving"] >= 5, counts


def test_reverse_volumes_selection_and_qp(reverse):
    """Eq. 11-13 with the continuous condition on the rows rebuilt from the finite differences."""
    _, cfg, results = reverse
    rows, _ = _continuous_rows_checked(cfg, results)
    active, ambiguous = _check_volumes_selection_qp(cfg, results, rows)
    assert active >= 1 and ambiguous <= 2, (active, ambiguous)      # alpha = 5 leaves most nominals alone here


# ---------------------------------------------------------------------------------------- overrides
def test_barrier_margin_bounds_and_tilted_halfplane(overridden):
    """load_filter overrides: barrier_margin 0.3 (in b only: certification stays H > 0), |psi| <= 0.25 and
    V <= 12.5 as extra state bounds, and a road edge with a z component: H_T, the rows, volumes, selection
    and QP against the reference read from the same overrides; the new bounds are active somewhere."""
    filt, cfg, results = overridden
    assert float(filt.params.barrier_margin) == cfg.barrier_margin == 0.3
    for (label, *_), _, info, ref in results:
        np.testing.assert_allclose(info.rollouts, ref["rollouts"], rtol=0,
                                   atol=ROLLOUT_ATOL * (1 + np.abs(ref["rollouts"]).max()), err_msg=label)
    rows, _ = _sampled_rows_checked(cfg, results)
    _check_volumes_selection_qp(cfg, results, rows)
    hits = set()
    for (label, x, mu, obstacles, *_), _, info, ref in results:
        terms = R.constraint_terms(cfg, ref["rollouts"], np.arange(cfg.steps + 1) * cfg.dt, obstacles)
        j = np.argmin(terms.reshape(len(terms), -1), axis=1) % terms.shape[-1]
        names = ([f"obstacle {k}" for k in range(len(obstacles))] + ["tilted edge y >= -4.64", "edge y <= 5"]
                 + [f"{n} lower" for n, lo in zip(R.STATE_NAMES, cfg.state_lower) if np.isfinite(lo)]
                 + [f"{n} upper" for n, hi in zip(R.STATE_NAMES, cfg.state_upper) if np.isfinite(hi)])
        hits |= {names[k] for k in j}
    assert {"V upper", "psi upper", "tilted edge y >= -4.64"} <= hits, hits


def test_reference_qp_is_the_optimum():
    """The reference's exact 2-D QP against scipy's SLSQP on random rows and boxes (of unit scale, where
    SLSQP is well conditioned): feasible exactly when some box vertex reaches b, never a worse objective,
    and the same point where SLSQP converged."""
    from scipy.optimize import minimize

    rng = np.random.default_rng(3)
    compared = 0
    for _ in range(200):
        hi = rng.uniform(0.5, 2.0, 2)
        lo = -rng.uniform(0.5, 2.0, 2)
        a = rng.normal(size=2) * rng.choice([1.0, 1e-3])
        u_nom = rng.uniform(1.3 * lo, 1.3 * hi)
        b = a @ rng.uniform(1.2 * lo, 1.2 * hi)
        u, feasible = R.solve_qp(u_nom, a, b, lo, hi)
        assert feasible == (b <= np.sum(np.maximum(a * lo, a * hi)))
        if not feasible:
            continue
        assert a @ u >= b - 1e-12 * (1 + abs(b)) and np.all(u >= lo) and np.all(u <= hi)
        res = minimize(lambda z: np.sum((z - u_nom) ** 2), np.clip(u_nom, lo, hi), method="SLSQP",
                       bounds=list(zip(lo, hi)), constraints=[{"type": "ineq", "fun": lambda z: a @ z - b}],
                       options={"ftol": 1e-14, "maxiter": 200})
        if res.success and a @ res.x >= b - 1e-12 and np.all(res.x >= lo - 1e-12) and np.all(res.x <= hi + 1e-12):
            assert np.sum((u - u_nom) ** 2) <= res.fun + 1e-7       # SLSQP meets the row to ~1e-12 / |a|
            np.testing.assert_allclose(u, res.x, atol=1e-5)
            compared += 1
    assert compared >= 100, compared


# ---------------------------------------------------------------------------------------- known defect: standstill
# Once V = 0 the lateral dynamics keep running with V_s = v0 = 0.5 m/s: one RK2 step of the (r, beta) dynamics
# then has spectral radius ~24 (3.05 at V = 1 m/s, 0.84 at 2 m/s; the reference shows the same, it is the
# model + integrator, not the JAX code). Proposed fix (plcbf_ros/models/vehicle.py, project): a car at rest
# does not yaw or slide, r = beta = 0 where the step ends at V = 0; or V_s >= ~2 m/s (v0 = 2), which changes
# the model by (v0 / V)^2 = 4 % at 10 m/s. Not applied: it changes the simulated world (HighwayWorld) too.
STANDSTILL = "vehicle model: yaw/sideslip rollout unstable at rest (V_s = v0 = 0.5 m/s, RK2 at dt = 0.05)"


@pytest.mark.xfail(strict=True, reason=STANDSTILL)
def test_standstill_keeps_the_stop_policy_certified(shipped):
    """Braking to rest on an empty dry road from 5 m/s with a yaw rate of 0.01 rad/s: the stop policy's
    predicted sideslip stays small and the policy stays certified. Today the sideslip of the car at rest
    oscillates up to ~0.86 rad > 45 deg (the loss-of-control bound) and H_stop ~ -0.07."""
    filt, _, _ = shipped
    stop = filt.policy_names.index("stop")
    _, info = filt.step(np.array([20.0, 0.0, 0.0, 0.01, 0.005, 5.0, 0.0, 0.0]), filt.empty_snapshot(1.0), np.zeros(2))
    assert np.abs(info.rollouts[stop][:, 4]).max() < 0.1 and info.H[stop] > 0, (info.H, info.rollouts[stop][-1])


def test_standstill_input_derivative_is_bounded(shipped):
    """Straight braking to rest on ice from 3 m/s (at rest after 2.5 s): the stop policy's dH_next/d delta_dot
    is of the order of its finite differences (|.| < 1e3, they are 0 and +-1.5e5 one-sided at this kink).
    The rollout's tangent grows ~24x per step at rest, but every sample ties at H = 45 deg (the sideslip
    bound, sideslip 0 throughout): the default 'forward' layout differentiates the earliest minimising
    sample (a valid one-sided derivative); the 'rows' and 'reverse' layouts average the tangents of the
    tied samples and give L_g H ~ 1e25 here."""
    filt, cfg, _ = shipped
    stop = filt.policy_names.index("stop")
    x = np.array([40.0, 0.0, 0.0, 0.0, 0.0, 3.0, 0.0, 0.0])
    obstacles = np.array([[50.0, 0.0, 0.0, 0.0, 0.0, 0.0, 2.0]])
    _, info = filt.step(x, make_snapshot(obstacles, 0.25, 4), np.zeros(2))
    assert np.all(np.abs(info.LgH[stop] * DT) < 1e3), info.LgH[stop]
