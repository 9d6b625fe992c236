"""An independent NumPy double integrator for the switching-method tests (test_mps, test_gatekeeper).

Written from the equations only (p' = v, v' = u, |u_i| <= a_max, the stop policy
-a_max clip(v / v_eps, -1, 1), inputs held over each control period, the config's integrator), with
its constants read straight from the YAML files, not from the library.
"""
from pathlib import Path

import numpy as np
import yaml

CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"


def _di_constants():
    """dt, N, integrator, a_max, robot radius and the stop policy's v_eps, read from the YAML files."""
    block = yaml.safe_load(CONFIG.read_text())["/**/safety_filter"]["ros__parameters"]
    lib = yaml.safe_load((CONFIG.parent / block["library_file"]).read_text())["policies"]
    stop = next(p for p in lib if p["name"] == "stop")
    nominal = next(p for p in lib if p["name"] == "nominal")
    assert nominal["type"] == "nominal", "the reference holds the received command as the nominal policy"
    assert block.get("policy_hold", "zoh") == "zoh", "the reference below holds inputs over dt"
    assert block["integrator"] in ("rk4", "euler"), "the reference below implements rk4 and euler"
    dt = float(block["dt"])
    return dict(dt=dt, N=int(round(float(block["horizon"]) / dt)), integrator=block["integrator"],
                a_max=float(block["model_params"]["a_max"]), r_robot=float(block["robot_radius"]),
                v_eps=float(stop.get("params", {}).get("v_eps", 0.1)))


C = _di_constants()
DT, N, A_MAX, R_ROBOT = C["dt"], C["N"], C["a_max"], C["r_robot"]


def pi_stop(x):
    return -A_MAX * np.clip(np.asarray(x[2:4], float) / C["v_eps"], -1.0, 1.0)


def box(u):
    return np.clip(np.asarray(u, float), -A_MAX, A_MAX)


def di_step(x, u):
    """One control period of p' = v, v' = u with u held."""
    def f(z):
        return np.concatenate([z[2:4], u])

    if C["integrator"] == "euler":
        return x + DT * f(x)
    k1 = f(x)
    k2 = f(x + 0.5 * DT * k1)
    k3 = f(x + 0.5 * DT * k2)
    k4 = f(x + DT * k3)
    return x + DT / 6.0 * (k1 + 2 * k2 + 2 * k3 + k4)


def h_ref(x, t, obstacles):
    obstacles = np.asarray(obstacles, float).reshape(-1, 7)
    centres = obstacles[:, 0:2] + t * obstacles[:, 3:5]
    return float(np.min(np.linalg.norm(x[0:2] - centres, axis=1) - obstacles[:, 6] - R_ROBOT))


def switched_value(x0, u_nom, s, obstacles):
    """min_{k=0..s+N} h(x_k, k dt) of: u_nom (boxed) for steps 0..s-1 (the nominal policy holds the
    received command), pi_stop after."""
    x = np.asarray(x0, float)
    u_hold = box(u_nom)
    hs = [h_ref(x, 0.0, obstacles)]
    for k in range(s + N):
        x = di_step(x, u_hold if k < s else box(pi_stop(x)))
        hs.append(h_ref(x, (k + 1) * DT, obstacles))
    return min(hs)


def random_inputs(rng, count: int = 10):
    """(x, u_nom) pairs: random states and nominals, every other nominal with one NaN / inf / huge entry."""
    specials = [np.nan, np.inf, -np.inf, 1e9, -1e9]
    for i in range(count):
        x = np.array([rng.uniform(-5, 1), rng.uniform(-2, 2), rng.uniform(-3, 3), rng.uniform(-3, 3)])
        u_nom = rng.uniform(-5, 5, size=2)
        if i % 2:
            u_nom[rng.integers(2)] = specials[(i // 2) % len(specials)]
        yield x, u_nom
