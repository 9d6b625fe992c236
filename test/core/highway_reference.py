"""An independent NumPy reference of the highway safety filter (paper eqs. 9-13, 22-25).

Written from the equations, not from the library (nothing of plcbf_ros is imported here):

* vehicle: the single-track model of eq. 23 with Fiala lateral tyres (eq. 24) and the friction-limited rear
  force (eq. 25), written in the slip angle alpha as the paper writes them; constants of
  ../shared/reference/parameters.md (VEHICLE); the low-speed regularisation V_s = (V + sqrt(V^2 + 4 v0^2)) / 2
  in the slip angles and beta', kinematics with max(V, 0), and the projection V in [0, V_max], |delta| <=
  delta_max, |tau| <= tau_max after each step, as docs/scenarios.md (highway) states them;
* policies (POLICY_DEFAULTS holds their documented default gains; the library file may override them):
  brake, lane_change, swerve (two stages by the rollout step k: a lateral target, an acceleration fraction and
  a torque target for k < switch_step, then the second ones) and plan_or_lane_keep, all first-order tracking of a steering and a torque target
  u = [k_delta (clip(delta_des) - delta), k_tau (tau_des - tau)] clipped to the input box. The lateral law
  delta_des = L r_des / V + k_r (r_des - r) - k_psi psi, r_des = a_y / V,
  a_y = clip(kp (y_target - py) - kd V sin(psi + beta), +-a_frac mu g), V taken as max(V, 1 m/s) in both
  divisions (the policy's docstring lacked the heading term, which its parameter k_psi names, and the speed
  floor, without which the law is undefined at rest; both are in that docstring now);
  lane keeping tracks the nearest lane centre and v_ref with a speed P-loop (documented as such, without
  its units): the acceleration k_v (v_ref - V) turned into a rear torque by m r_w; with a plan, the plan
  rows are applied open loop (the last one held past the end when hold_last = 1, else zero);
* the config's integrator (euler, rk2 = explicit midpoint, rk4) with the policy input held over each step;
* h(x, t): moving disks ||p - (p_o + v_o t)|| - r_o - r_robot (planar: x, y), half-planes
  [nx, ny, nz, offset] scaled to a unit normal, read for a planar robot at z = 0:
  (nx px + ny py - offset) / |n| - r_robot, and the finite state bounds x - lower, upper - x;
* H_T = min over the samples k = 0..N of h(x_k, k dt) (eq. 9); the sampled CBF condition over one held
  control period (docs/methods.md "Sampled-data CBF condition"): H_next(u) = min_{k=1..N+1} h with u held over the
  first step, the row a . u >= b with a = dH_next/du / dt (tilted along u_nom - pi where the linear model
  over-predicts H_next(u_nom)), b = -alpha (H - eps) - (H_next - H - dt a . pi) / dt; the continuous
  condition a = g^T grad H, b = -alpha (H - eps) - grad H . f - dH/dt (eq. 11); all derivatives by finite
  differences of the NumPy values (Differences: central, and one-sided ones for the kinks of the hard min and
  the clips, where autodiff returns a one-sided derivative);
* the admissible fraction of the input box (exact polygon clip, eq. 12), the selection rule and the QP of
  eq. 13 solved exactly in 2-D.

Arrays carry leading axes (policy P, start point B): states (P, B, 8), inputs (P, B, 2); the policy laws
and the dynamics take any leading axes.
"""
from __future__ import annotations

import dataclasses
import math
from pathlib import Path

import numpy as np
import yaml

CONFIG = Path(__file__).resolve().parents[2] / "config" / "highway.yaml"

# ../shared/reference/parameters.md, highway section (v0: the low-speed regularisation of docs/scenarios.md)
VEHICLE = dict(m=2500.0, Iz=5000.0, a=1.4, b=1.4, Cc_f=80000.0, Cc_r=100000.0, r_w=0.35, gamma=0.95, g=9.81,
               delta_max=math.radians(20.0), delta_rate_max=math.radians(50.0), tau_max=4000.0,
               tau_rate_max=8000.0, V_max=20.0, v0=0.5)
STATE_NAMES = ("px", "py", "psi", "r", "beta", "V", "delta", "tau")         # eq. 22
U_LO = np.array([-VEHICLE["delta_rate_max"], -VEHICLE["tau_rate_max"]])
U_HI = -U_LO

# Default gains of the three policy types (their documented defaults); library entries override them.
_LATERAL = dict(kp=4.0, kd=3.0, a_frac=1.2, k_r=0.3, k_psi=0.2, k_delta=20.0, k_tau=20.0)
POLICY_DEFAULTS = {
    "brake": dict(tau_brake=-4000.0, k_delta=8.0, k_tau=20.0),
    "lane_change": dict(_LATERAL),
    "plan_or_lane_keep": dict(_LATERAL, lane_width=4.0, v_ref=10.0, k_v=1.0, hold_last=1.0),
    "swerve": dict(_LATERAL, tau=0.0, switch_step=1e6, target_y2=0.0, a_frac2=1.2, tau2=0.0),
}


# ---------------------------------------------------------------------------------------- configuration
@dataclasses.dataclass(frozen=True)
class Policy:
    """One library entry: its type's default gains updated with the entry's params."""

    name: str
    type: str
    alpha: float
    params: dict


@dataclasses.dataclass(frozen=True)
class HighwayConfig:
    """The filter settings the reference needs, from config/highway.yaml and its library (plus overrides)."""

    dt: float
    steps: int
    integrator: str
    robot_radius: float
    halfplanes: np.ndarray         # (K, 4) as given
    state_lower: np.ndarray        # (8,), -inf where none
    state_upper: np.ndarray
    barrier_margin: float
    cbf_condition: str
    policies: tuple

    @classmethod
    def from_yaml(cls, overrides=None) -> "HighwayConfig":
        """The ``/**/safety_filter`` block with ``overrides`` applied (as load_filter's overrides)."""
        block = dict(yaml.safe_load(CONFIG.read_text())["/**/safety_filter"]["ros__parameters"])
        block.update(overrides or {})
        assert block["model"] == "vehicle" and not block.get("model_params"), "VEHICLE holds the default vehicle"
        assert block.get("policy_hold", "zoh") == "zoh", "the reference holds each policy input over dt"
        assert block.get("method", "pl_cbf") == "pl_cbf"
        if "library" in block:
            entries = block["library"]
        else:
            entries = yaml.safe_load((CONFIG.parent / block["library_file"]).read_text())["policies"]
        default_alpha = float(block.get("alpha", 1.0))
        policies = tuple(Policy(e["name"], e["type"], float(e.get("alpha", default_alpha)),
                                dict(POLICY_DEFAULTS[e["type"]], **(e.get("params") or {}))) for e in entries)
        dt = float(block["dt"])

        def bounds(key, none):
            raw = block.get(key)
            return np.full(8, none) if raw is None else np.array([none if v is None else float(v) for v in raw])

        return cls(dt=dt, steps=int(round(float(block["horizon"]) / dt)), integrator=block.get("integrator", "rk4"),
                   robot_radius=float(block.get("robot_radius", 0.0)),
                   halfplanes=np.asarray(block.get("halfplanes", []), float).reshape(-1, 4),
                   state_lower=bounds("state_lower", -np.inf), state_upper=bounds("state_upper", np.inf),
                   barrier_margin=float(block.get("barrier_margin", 0.0)),
                   cbf_condition=block.get("cbf_condition", "continuous"), policies=policies)

    @property
    def alphas(self) -> np.ndarray:
        return np.array([p.alpha for p in self.policies])


# ---------------------------------------------------------------------------------------- vehicle (eqs. 23-25)
def fiala(alpha, Cc, Fy_max):
    """Eq. 24 in the slip angle alpha: cubic in tan(alpha) below alpha_sl = atan(3 Fy_max / Cc), saturated
    beyond with -Fy_max sgn(alpha)."""
    t = np.tan(alpha)
    inner = -Cc * t + Cc ** 2 / (3.0 * Fy_max) * np.abs(t) * t - Cc ** 3 / (27.0 * Fy_max ** 2) * t ** 3
    return np.where(np.abs(alpha) < np.arctan(3.0 * Fy_max / Cc), inner, -Fy_max * np.sign(alpha))


def drift(x, mu):
    """f(x) of eq. 23 (..., 8): the actuator states delta, tau have no drift (their rates are the inputs)."""
    P = VEHICLE
    psi, r, beta, V, delta, tau = (x[..., i] for i in range(2, 8))
    Fz_f = P["m"] * P["g"] * P["b"] / (P["a"] + P["b"])
    Fz_r = P["m"] * P["g"] * P["a"] / (P["a"] + P["b"])
    Vs = 0.5 * (V + np.sqrt(V ** 2 + 4.0 * P["v0"] ** 2))
    alpha_f = np.arctan((Vs * np.sin(beta) + P["a"] * r) / (Vs * np.cos(beta))) - delta
    alpha_r = np.arctan((Vs * np.sin(beta) - P["b"] * r) / (Vs * np.cos(beta)))
    Fx_f = 0.0
    Fx_r = mu * Fz_r * np.tanh(tau / (P["r_w"] * mu * Fz_r))                                       # eq. 25
    Fy_f = fiala(alpha_f, P["Cc_f"], np.sqrt((mu * Fz_f) ** 2 - P["gamma"] * Fx_f ** 2))
    Fy_r = fiala(alpha_r, P["Cc_r"], np.sqrt((mu * Fz_r) ** 2 - P["gamma"] * Fx_r ** 2))
    r_dot = (P["a"] * (Fx_f * np.sin(delta) + Fy_f * np.cos(delta)) - P["b"] * Fy_r) / P["Iz"]
    beta_dot = (Fx_f * np.sin(delta - beta) + Fy_f * np.cos(delta - beta) - Fx_r * np.sin(beta)
                + Fy_r * np.cos(beta)) / (P["m"] * Vs) - r
    V_dot = (Fx_f * np.cos(delta - beta) - Fy_f * np.sin(delta - beta) + Fx_r * np.cos(beta)
             + Fy_r * np.sin(beta)) / P["m"]
    Vk = np.maximum(V, 0.0)
    zero = np.zeros_like(V)
    return np.stack([Vk * np.cos(psi + beta), Vk * np.sin(psi + beta), r, r_dot, beta_dot, V_dot, zero, zero], -1)


INPUT_MATRIX = np.zeros((8, 2))
INPUT_MATRIX[6, 0] = INPUT_MATRIX[7, 1] = 1.0          # g: delta' = delta_dot, tau' = tau_dot


def xdot(x, u, mu):
    return drift(x, mu) + u @ INPUT_MATRIX.T


def project(x):
    lo = np.array([-np.inf] * 5 + [0.0, -VEHICLE["delta_max"], -VEHICLE["tau_max"]])
    hi = np.array([np.inf] * 5 + [VEHICLE["V_max"], VEHICLE["delta_max"], VEHICLE["tau_max"]])
    return np.clip(x, lo, hi)


def integrate(x, u, mu, dt, integrator):
    """One step with u held over dt, then the projection."""
    if integrator == "euler":
        nxt = x + dt * xdot(x, u, mu)
    elif integrator == "rk2":
        nxt = x + dt * xdot(x + 0.5 * dt * xdot(x, u, mu), u, mu)
    elif integrator == "rk4":
        k1 = xdot(x, u, mu)
        k2 = xdot(x + 0.5 * dt * k1, u, mu)
        k3 = xdot(x + 0.5 * dt * k2, u, mu)
        k4 = xdot(x + dt * k3, u, mu)
        nxt = x + dt / 6.0 * (k1 + 2.0 * k2 + 2.0 * k3 + k4)
    else:
        raise ValueError(f"reference: integrator {integrator!r} not implemented")
    return project(nxt)


# ---------------------------------------------------------------------------------------- policies
def _tracking(delta_des, tau_des, x, p):
    delta_des = np.clip(delta_des, -VEHICLE["delta_max"], VEHICLE["delta_max"])
    return np.stack([p["k_delta"] * (delta_des - x[..., 6]), p["k_tau"] * (tau_des - x[..., 7])], -1)


def _steer_to(y_target, x, p, mu):
    """Steering target of the lateral law (module docstring)."""
    py, psi, r, beta, V = x[..., 1], x[..., 2], x[..., 3], x[..., 4], x[..., 5]
    a_lim = p["a_frac"] * mu * VEHICLE["g"]
    a_y = np.clip(p["kp"] * (y_target - py) - p["kd"] * V * np.sin(psi + beta), -a_lim, a_lim)
    V1 = np.maximum(V, 1.0)
    r_des = a_y / V1
    return (VEHICLE["a"] + VEHICLE["b"]) * r_des / V1 + p["k_r"] * (r_des - r) - p["k_psi"] * psi


def policy_input(pol: Policy, x, k: int, mu, plan=None):
    """pi(x_k, k) clipped to the input box (..., 2); plan: (K, 2) rows of the nominal plan or None."""
    p = pol.params
    if pol.type == "brake":
        u = _tracking(np.zeros_like(x[..., 0]), p["tau_brake"], x, p)
    elif pol.type == "lane_change":
        u = _tracking(_steer_to(p["target_y"], x, p, mu), 0.0, x, p)
    elif pol.type == "swerve":            # two stages by the rollout step: (target_y, a_frac, tau), then the 2s
        first = k < p["switch_step"]
        q = dict(p, a_frac=p["a_frac"] if first else p["a_frac2"])
        u = _tracking(_steer_to(p["target_y"] if first else p["target_y2"], x, q, mu),
                      p["tau"] if first else p["tau2"], x, p)
    elif pol.type == "plan_or_lane_keep":
        if plan is not None and len(plan):
            row = plan[min(k, len(plan) - 1)] if (k < len(plan) or p["hold_last"] >= 0.5) else np.zeros(2)
            u = np.broadcast_to(np.asarray(row, float), x.shape[:-1] + (2,))
        else:
            lane_y = p["lane_width"] * np.round(x[..., 1] / p["lane_width"])
            tau_des = p["k_v"] * (p["v_ref"] - x[..., 5]) * VEHICLE["m"] * VEHICLE["r_w"]
            u = _tracking(_steer_to(lane_y, x, p, mu), tau_des, x, p)
    else:
        raise ValueError(f"reference: policy type {pol.type!r} not implemented")
    return np.clip(u, U_LO, U_HI)


# ---------------------------------------------------------------------------------------- constraints
def constraint_terms(cfg: HighwayConfig, x, t, obstacles):
    """Every constraint value at states x (..., 8) and times t (broadcast to x's leading axes):
    (..., M + K + finite bounds)."""
    obstacles = np.asarray(obstacles, float).reshape(-1, 7)
    p = x[..., 0:2]
    centres = obstacles[:, 0:2] + np.asarray(t, float)[..., None, None] * obstacles[:, 3:5]
    terms = [np.linalg.norm(p[..., None, :] - centres, axis=-1) - obstacles[:, 6] - cfg.robot_radius]
    hp = cfg.halfplanes
    if len(hp):
        norm = np.linalg.norm(hp[:, 0:3], axis=1)
        terms.append((p @ hp[:, 0:2].T - hp[:, 3]) / norm - cfg.robot_radius)
    lo, hi = np.isfinite(cfg.state_lower), np.isfinite(cfg.state_upper)
    terms += [x[..., lo] - cfg.state_lower[lo], cfg.state_upper[hi] - x[..., hi]]
    return np.concatenate(terms, axis=-1)


# ---------------------------------------------------------------------------------------- rollouts and values
def rollout(cfg: HighwayConfig, X0, mu, plan=None, held=None):
    """States (P, B, S + 1, 8) of every library policy: row p of X0 (P, B, 8) rolls out policy p. S = N
    steps of the policy, or with held (P, B, 2) that input held over the first step and the policy after
    it, S = N + 1 (the sampled condition's shifted rollout)."""
    x = np.asarray(X0, float)
    out = [x]
    for k in range(cfg.steps + (held is not None)):
        if k == 0 and held is not None:
            u = np.asarray(held, float)
        else:
            u = np.stack([policy_input(pol, x[p], k, mu, plan) for p, pol in enumerate(cfg.policies)])
        x = integrate(x, u, mu, cfg.dt, cfg.integrator)
        out.append(x)
    return np.stack(out, axis=-2)


def hard_min(cfg: HighwayConfig, xs, obstacles, first: int, last: int, t0: float = 0.0):
    """(value, active) over the leading axes of xs (..., S + 1, 8): min over samples first..last of
    h(x_k, t0 + k dt); active = the flat index of the minimising (sample, term) pair (it changes where the
    value has a kink)."""
    k = np.arange(first, last + 1)
    terms = constraint_terms(cfg, xs[..., first:last + 1, :], t0 + k * cfg.dt, obstacles)   # (..., S, T)
    flat = terms.reshape(terms.shape[:-2] + (-1,))
    j = np.argmin(flat, axis=-1)
    return np.take_along_axis(flat, j[..., None], -1)[..., 0], j


def values(cfg: HighwayConfig, X0, mu, obstacles, plan=None):
    """H_T (eq. 9) of every policy p from the start states X0 (P, B, 8): (values (P, B), active (P, B))."""
    return hard_min(cfg, rollout(cfg, X0, mu, plan), obstacles, 0, cfg.steps)


def next_values(cfg: HighwayConfig, x0, U, mu, obstacles, plan=None):
    """H_next(u) = min_{k=1..N+1} h for each held first input of U (P, B, 2) from x0 (8,): (P, B) twice."""
    X0 = np.broadcast_to(np.asarray(x0, float), U.shape[:-1] + (8,))
    return hard_min(cfg, rollout(cfg, X0, mu, plan, held=U), obstacles, 1, cfg.steps + 1)


@dataclasses.dataclass(frozen=True)
class Differences:
    """Finite differences of one scalar per policy at z0, (P, d), with steps h (d,): the central one,
    Richardson-extrapolated from h and 2h (O(h^4)), and the two one-sided second-order ones, forward
    (-3 v0 + 4 v(h) - v(2h)) / 2h and backward. ``kink``: the two sides disagree (the hard min switches its
    active term, a clip or the tyre saturates within 2h, or z0 sits exactly on such a kink: the policies'
    deadbeat tracking, k dt = 1, lands rollouts exactly on the input clip)."""

    central: np.ndarray
    forward: np.ndarray
    backward: np.ndarray
    kink: np.ndarray
    steps: np.ndarray
    fn: object = dataclasses.field(repr=False, compare=False)
    z0: np.ndarray = dataclasses.field(repr=False, compare=False)

    def resolve(self, value, atol):
        """(derivative, ok), (P, d): central where smooth; at a kink ``value`` (the derivative under test)
        clipped to the interval between the one-sided ones (the generalised derivative of a piecewise smooth
        function: autodiff returns one side, or a mix where several kinks meet along the rollout). ok where
        ``value`` is within ``atol`` of it."""
        value = np.asarray(value, float)
        lo, hi = np.minimum(self.forward, self.backward), np.maximum(self.forward, self.backward)
        ref = np.where(self.kink, np.clip(value, lo, hi), self.central)
        return ref, np.abs(value - ref) <= atol

    def finer(self, factor: float = 8.0) -> "Differences":
        """The same differences with steps h / factor (for rollouts too curved, or a kink too close, at h)."""
        return finite_differences(self.fn, self.z0, self.steps / factor)


def finite_differences(fn, z0, steps) -> Differences:
    """Finite differences of fn (batched: Z (P, B, d) -> (values (P, B), active (P, B))) at z0 (P, d) with
    the per-coordinate steps h (d,)."""
    z0 = np.asarray(z0, float)
    steps = np.asarray(steps, float)
    d = z0.shape[-1]
    E = np.diag(steps)
    Z = np.concatenate([z0[:, None], z0[:, None] + E, z0[:, None] - E, z0[:, None] + 2 * E, z0[:, None] - 2 * E], 1)
    v, _ = fn(Z)
    v0, vp, vm, vp2, vm2 = v[:, 0], *(v[:, 1 + i * d:1 + (i + 1) * d] for i in range(4))
    v0 = v0[:, None]
    forward = (-3.0 * v0 + 4.0 * vp - vp2) / (2 * steps)
    backward = (3.0 * v0 - 4.0 * vm + vm2) / (2 * steps)
    kink = np.abs(forward - backward) > kink_threshold(forward + backward, v0, steps)
    central = (4.0 * (vp - vm) / (2 * steps) - (vp2 - vm2) / (4 * steps)) / 3.0
    return Differences(central, forward, backward, kink, steps, fn, z0)


def kink_threshold(twice_slope, value, steps):
    """Largest smooth disagreement of the one-sided differences: 1e-6 relative (their O(h^2) terms) plus
    1e-11 (1 + |value|) / h (the rollouts' rounding, measured at <= 1.3e-14 (1 + |H|) / h on the test states)."""
    return 1e-6 * np.abs(twice_slope) + 1e-11 * (1.0 + np.abs(value)) / steps


# step sizes: ~1e-5 of each input's range; states: 1e-5 m, m/s, 1e-6 rad(/s), 1e-2 N m; clock 1e-5 s
U_STEPS = 1e-5 * U_HI
X_STEPS = np.array([1e-5, 1e-5, 1e-6, 1e-6, 1e-6, 1e-5, 1e-6, 1e-2])
T_STEP = 1e-5


def policy_inputs(cfg: HighwayConfig, x0, mu, plan=None):
    """pi_p(x0) of every policy, (P, 2)."""
    return np.stack([policy_input(pol, np.asarray(x0, float)[None], 0, mu, plan)[0] for pol in cfg.policies])


def held_step_values(cfg: HighwayConfig, x0, u_nom, mu, obstacles, plan=None) -> dict:
    """Every policy's values for the sampled condition at x0 (arrays over the P policies): H, pi(x0),
    H_next(pi), H_next(clip(u_nom)), the rollouts (P, N + 1, 8) and the finite differences of H_next in the
    held input at pi. Holding pi over the first step is the policy's own first step, so H and H_next come
    from the same rollout (samples 0..N and 1..N + 1)."""
    P = len(cfg.policies)
    pi = policy_inputs(cfg, x0, mu, plan)
    u_chk = np.clip(u_nom, U_LO, U_HI)
    U = np.stack([pi, np.broadcast_to(u_chk, pi.shape)], 1)                         # (P, 2, 2)
    xs = rollout(cfg, np.broadcast_to(np.asarray(x0, float), (P, 2, 8)), mu, plan, held=U)
    H = hard_min(cfg, xs[:, 0], obstacles, 0, cfg.steps)[0]
    Hn = hard_min(cfg, xs, obstacles, 1, cfg.steps + 1)[0]
    fd = finite_differences(lambda V: next_values(cfg, x0, V, mu, obstacles, plan), pi, U_STEPS)
    return dict(H=H, pi=pi, u_check=u_chk, H_next=Hn[:, 0], H_next_nom=Hn[:, 1], rollouts=xs[:, 0, :-1], fd=fd)


def sampled_rows(cfg: HighwayConfig, v: dict, dH_next) -> dict:
    """The sampled condition's rows a . u >= b of every policy from held_step_values ``v`` and dH_next/du
    (P, 2): the secant tilt along d = clip(u_nom) - pi where H_next + dH_next . d over-predicts
    H_next(u_nom), a = dH_next / dt, L_f H = (H_next - H - dt a . pi) / dt, b = -alpha (H - eps) - L_f H."""
    d = v["u_check"][None] - v["pi"]
    dd = np.sum(d * d, axis=1)
    gap = np.minimum(v["H_next_nom"] - (v["H_next"] + np.sum(dH_next * d, axis=1)), 0.0)
    tilt = np.where(dd > 1e-12, gap / np.where(dd > 1e-12, dd, 1.0), 0.0)[:, None] * d
    a = (dH_next + tilt) / cfg.dt
    lfh = (v["H_next"] - v["H"]) / cfg.dt - np.sum(a * v["pi"], axis=1)
    return dict(a=a, lfh=lfh, b=-cfg.alphas * (v["H"] - cfg.barrier_margin) - lfh, tilted=gap < 0)


def state_gradient_values(cfg: HighwayConfig, x0, mu, obstacles, plan=None) -> dict:
    """Every policy's H at x0 with finite differences in the state (P, 8) and in the snapshot clock (P, 1):
    shifting the clock by s moves the obstacles along their velocities (p_o + v_o s); the rollout stays."""
    P = len(cfg.policies)
    X0 = np.broadcast_to(np.asarray(x0, float), (P, 1, 8))
    H = values(cfg, X0, mu, obstacles, plan)[0][:, 0]
    fd_x = finite_differences(lambda X: values(cfg, X, mu, obstacles, plan), X0[:, 0], X_STEPS)
    xs = rollout(cfg, X0, mu, plan)[:, 0]
    return dict(H=H, fd_x=fd_x, fd_t=clock_differences(cfg, xs, obstacles), pi=policy_inputs(cfg, x0, mu, plan))


def clock_differences(cfg: HighwayConfig, xs, obstacles) -> Differences:
    """d/ds of min_k h(x_k, s + k dt) at s = 0 for rollouts xs (P, N + 1, 8): the snapshot clock moves the
    obstacles (p_o + v_o s), not the rollouts."""
    def at(S):
        return hard_min(cfg, np.broadcast_to(xs[:, None], (xs.shape[0], S.shape[1]) + xs.shape[1:]), obstacles, 0,
                        cfg.steps, t0=S[..., 0][..., None])
    return finite_differences(at, np.zeros((xs.shape[0], 1)), np.array([T_STEP]))


def continuous_rows(cfg: HighwayConfig, H, x0, mu, grad, dHdt) -> dict:
    """Eq. 11's rows of every policy from grad H (P, 8) and dH/dt (P,): a = g^T grad H,
    L_f H = grad H . f + dH/dt, b = -alpha (H - eps) - L_f H."""
    lfh = grad @ drift(np.asarray(x0, float), mu) + dHdt
    return dict(a=grad @ INPUT_MATRIX, lfh=lfh, b=-cfg.alphas * (H - cfg.barrier_margin) - lfh)


# ---------------------------------------------------------------------------------------- volume, selection, QP
def admissible_fraction(a, b, lo=U_LO, hi=U_HI) -> float:
    """Share of the box [lo, hi] (2-D) where a . u >= b: the box clipped by the half-plane, shoelace area."""
    corners = [np.array([lo[0], lo[1]]), np.array([hi[0], lo[1]]), np.array([hi[0], hi[1]]), np.array([lo[0], hi[1]])]
    keep = []
    for p, q in zip(corners, corners[1:] + corners[:1]):
        sp, sq = a @ p - b, a @ q - b
        if sp >= 0:
            keep.append(p)
        if (sp >= 0) != (sq >= 0):
            keep.append(p + (q - p) * sp / (sp - sq))
    if len(keep) < 3:
        return 0.0
    P = np.array(keep)
    area = 0.5 * abs(P[:, 0] @ np.roll(P[:, 1], -1) - P[:, 1] @ np.roll(P[:, 0], -1))
    return float(area / np.prod(hi - lo))


def select(H, volume, tie: float = 1e-9) -> int:
    """Eq. 12: the largest volume among the policies with H > 0 (ties within ``tie`` to the larger H);
    without a certified policy, the largest H."""
    H, volume = np.asarray(H), np.asarray(volume)
    safe = H > 0
    if not safe.any():
        return int(np.argmax(H))
    cand = safe & (volume >= volume[safe].max() - tie)
    return int(np.argmax(np.where(cand, H, -np.inf)))


def solve_qp(u_nom, a, b, lo=U_LO, hi=U_HI):
    """Eq. 13 in 2-D, exactly: min ||u - u_nom||^2 over the box with a . u >= b. Returns (u, feasible).

    If clip(u_nom) satisfies the row it is the answer; otherwise the row is active at the optimum and the
    answer is u_nom projected onto the segment {a . u = b} inside the box. Infeasible when no box point
    reaches b (then the box vertex maximising a . u)."""
    u_nom, a = np.asarray(u_nom, float), np.asarray(a, float)
    c = np.clip(u_nom, lo, hi)
    if a @ c >= b:
        return c, True
    best = np.where(a > 0, hi, np.where(a < 0, lo, c))
    if a @ best < b:
        return best, False
    p0 = b * a / (a @ a)                      # a point of the line a . u = b
    d = np.array([-a[1], a[0]]) / np.linalg.norm(a)
    s_lo, s_hi = -np.inf, np.inf
    for j in range(2):                        # the line's parameter range inside the box
        if abs(d[j]) > 1e-300:
            s1, s2 = (lo[j] - p0[j]) / d[j], (hi[j] - p0[j]) / d[j]
            s_lo, s_hi = max(s_lo, min(s1, s2)), min(s_hi, max(s1, s2))
    s = np.clip((u_nom - p0) @ d, s_lo, s_hi)
    return np.clip(p0 + s * d, lo, hi), True
