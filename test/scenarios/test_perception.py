"""The perception model (scenarios/perception.py) against NumPy: noise moments, exact latency, drops, friction."""
import numpy as np
import pytest

from plcbf_ros.models import make_model
from plcbf_ros.scenarios.perception import Perception, PerceptionModel, perception_for

NAMES = ("px", "py", "vx", "vy")
DT = 0.05


def obstacle_rows(k, n=3):
    """True obstacle rows at step k: row j at (j + 0.1 k, -j, 0) with velocity (2, 0.5, 0), radius 1 + j."""
    return np.array([[j + 0.1 * k, -j, 0.0, 2.0, 0.5, 0.0, 1.0 + j] for j in range(n)])


def run(model, steps, n_map=0, x_of=lambda k: np.array([k, 2.0 * k, 0.5, -1.0]), mu_of=lambda k: 1.0,
        seed=0, predictor=None, u_of=None):
    per = Perception(model, NAMES, DT, np.random.default_rng(seed), n_map, predictor)
    out = []
    for k in range(steps):
        out.append(per.observe(x_of(k), obstacle_rows(k), mu_of(k)))
        per.applied(np.zeros(2) if u_of is None else u_of(k))
    return out


@pytest.mark.parametrize("noise", ["gaussian", "uniform"])
def test_state_noise_moments_per_state(noise):
    """Mean 0 and the stated scale per state by name (sigma; uniform: half-width, variance s^2 / 3, |e| <= s);
    unnamed states exact. N = 8000: the sample mean is within 5 sigma / sqrt(N), the variance within 5 % (> 3 sd of the estimate)."""
    scales = {"px": 0.05, "vy": 0.2}
    m = PerceptionModel.from_dict({"state_noise": scales, "noise": noise}, NAMES)
    N = 8000
    out = run(m, N, x_of=lambda k: np.zeros(4))
    E = np.array([o[0] for o in out])
    for i, name in enumerate(NAMES):
        s = scales.get(name, 0.0)
        if s == 0:
            assert np.all(E[:, i] == 0.0)
            continue
        var = s ** 2 if noise == "gaussian" else s ** 2 / 3
        assert abs(E[:, i].mean()) < 5 * np.sqrt(var / N)
        assert np.var(E[:, i]) == pytest.approx(var, rel=0.05)
        if noise == "uniform":
            assert np.max(np.abs(E[:, i])) <= s
    # independent over steps and between states
    assert abs(np.corrcoef(E[1:, 0], E[:-1, 0])[0, 1]) < 5 / np.sqrt(N)
    assert abs(np.corrcoef(E[:, 0], E[:, 3])[0, 1]) < 5 / np.sqrt(N)


def test_latency_delivers_exactly_the_state_and_obstacles_of_L_steps_ago():
    m = PerceptionModel.from_dict({"latency": 0.1}, NAMES)          # L = 2 steps
    out = run(m, 10)
    for k, (x_hat, obs_hat, mu_hat) in enumerate(out):
        j = max(k - 2, 0)
        np.testing.assert_array_equal(x_hat, [j, 2.0 * j, 0.5, -1.0])
        np.testing.assert_array_equal(obs_hat, obstacle_rows(j))
        assert mu_hat == 1.0


def test_latency_compensation_recovers_the_true_state_of_a_double_integrator():
    """With no noise, the state L steps old advanced through the L commands applied since equals the truth
    (RK4 is exact for a double integrator under a held input); the obstacles are advanced by velocity x age."""
    from plcbf_ros.core.predict import make_predictor

    di = make_model("double_integrator", a_max=0.5)
    predictor = make_predictor(di)
    us = [np.array([0.3 * np.sin(k), -0.2]) for k in range(12)]
    xs = [np.array([0.0, 1.0, 0.5, -0.3])]
    for u in us:                                   # the truth: exact ZOH of p'' = u
        p, v = xs[-1][:2], xs[-1][2:]
        xs.append(np.concatenate([p + v * DT + 0.5 * u * DT ** 2, v + u * DT]))
    m = PerceptionModel.from_dict({"latency": 0.15, "compensate_latency": True}, NAMES)
    out = run(m, 12, x_of=lambda k: xs[k], predictor=predictor, u_of=lambda k: us[k])
    for k, (x_hat, obs_hat, _) in enumerate(out):
        np.testing.assert_allclose(x_hat, xs[k], atol=1e-12)
        j = max(k - 3, 0)
        expect = obstacle_rows(j)
        expect[:, 0:3] += (k - j) * DT * expect[:, 3:6]
        np.testing.assert_allclose(obs_hat, expect, atol=1e-12)


def test_obstacle_errors_spare_the_map_rows_and_bias_the_radius():
    m = PerceptionModel.from_dict({"obstacle_position_noise": 0.1, "obstacle_velocity_noise": 0.3,
                                   "obstacle_radius_bias": -0.2, "noise": "uniform"}, NAMES)
    out = run(m, 3000, n_map=1)
    D = np.array([o[1] - obstacle_rows(k) for k, o in enumerate(out)])      # (steps, 3 rows, 7)
    assert np.all(D[:, 0, :] == 0.0)                                        # the map row: exact
    pos, vel = D[:, 1:, 0:3].ravel(), D[:, 1:, 3:6].ravel()
    assert np.max(np.abs(pos)) <= 0.1 and np.var(pos) == pytest.approx(0.1 ** 2 / 3, rel=0.05)
    assert np.max(np.abs(vel)) <= 0.3 and np.var(vel) == pytest.approx(0.3 ** 2 / 3, rel=0.05)
    np.testing.assert_allclose(D[:, 1:, 6], -0.2, atol=1e-12)


def test_a_dropped_update_repeats_the_last_delivered_rows():
    m = PerceptionModel.from_dict({"obstacle_position_noise": 0.1, "drop_probability": 0.4}, NAMES)
    out = run(m, 4000)
    fresh = np.array([np.allclose(o[1][:, 3:], obstacle_rows(k)[:, 3:], atol=0.0) and
                      not np.allclose(o[1][:, 0], out[k - 1][1][:, 0]) for k, o in enumerate(out) if k > 0])
    repeated = np.array([np.array_equal(out[k][1], out[k - 1][1]) for k in range(1, len(out))])
    assert np.all(fresh | repeated) and not np.any(fresh & repeated)
    assert repeated.mean() == pytest.approx(0.4, abs=5 * np.sqrt(0.24 / len(repeated)))


def test_friction_is_delayed_and_biased_exactly():
    m = PerceptionModel.from_dict({"friction_delay": 0.25, "friction_bias": 0.1}, NAMES)    # D = 5 steps
    mu = lambda k: 1.0 if k < 10 else 0.25                                              # onto the ice at step 10
    out = run(m, 20, mu_of=mu)
    for k, (_, _, mu_hat) in enumerate(out):
        assert mu_hat == pytest.approx(mu(max(k - 5, 0)) + 0.1, abs=1e-15)


def test_scaled_scales_every_error():
    m = PerceptionModel.from_dict({"state_noise": {"px": 0.1}, "obstacle_position_noise": 0.2, "latency": 0.1,
                                   "friction_bias": -0.1, "drop_probability": 0.2}, NAMES)
    s = m.scaled(0.5)
    assert s.state_noise == {"px": 0.05} and s.obstacle_position_noise == 0.1 and s.latency == 0.05
    assert s.friction_bias == -0.05 and s.drop_probability == 0.1
    assert m.scaled(0.0) == PerceptionModel.from_dict({"state_noise": {"px": 0.0}}, NAMES)


@pytest.mark.parametrize("raw,match", [
    ({"state_noise": {"speed": 0.1}}, "unknown state"),
    ({"state_noise": {"px": -0.1}}, "state_noise.px"),
    ({"latency": float("nan")}, "latency"),
    ({"drop_probability": 1.0}, "drop_probability"),
    ({"noise": "laplace"}, "noise"),
    ({"nosie": 0.1}, "unknown key"),
])
def test_bad_perception_files_are_refused_by_name(raw, match):
    with pytest.raises(ValueError, match=match):
        PerceptionModel.from_dict(raw, NAMES)


def test_compensation_without_a_predictor_is_refused():
    m = PerceptionModel.from_dict({"latency": 0.1, "compensate_latency": True}, NAMES)
    with pytest.raises(ValueError, match="predictor"):
        Perception(m, NAMES, DT, np.random.default_rng(0))


def test_the_closed_loop_gives_planner_and_filter_the_estimate_and_keeps_the_truth(di_shipped):
    """run_episode with a perception: the recorded states are the truth (world.step of the applied commands),
    the filter's inputs the estimates (episode.perceived = truth + the seeded noise, drawn again here)."""
    from plcbf_ros.scenarios.closed_loop import run_episode
    from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld, GoToGoalPlanner

    world = DoubleIntegratorWorld()
    m = PerceptionModel.from_dict({"state_noise": {"px": 0.05, "py": 0.05}}, world.state_names)
    per = perception_for(m, world, np.random.default_rng(7))
    ep = run_episode(world, GoToGoalPlanner(), di_shipped, steps=30, perception=per)
    rng = np.random.default_rng(7)
    noise = np.array([rng.standard_normal(4) * [0.05, 0.05, 0, 0] for _ in range(30)])
    np.testing.assert_allclose(ep.perceived, ep.states[:-1] + noise, atol=1e-12)
    for k in range(30):
        np.testing.assert_allclose(ep.states[k + 1], world.step(ep.states[k], ep.u[k]), atol=1e-12)
