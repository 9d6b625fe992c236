"""State-age compensation (core/predict.py) against closed forms, and its effect on a delayed closed loop."""
import numpy as np
import pytest

from plcbf_ros.config import load_filter
from plcbf_ros.core.predict import make_predictor
from plcbf_ros.core.snapshot import make_snapshot
from plcbf_ros.models import make_model
from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld


def test_double_integrator_prediction_is_the_exact_held_input_motion():
    predict = make_predictor(make_model("double_integrator", a_max=0.5))
    x, u, age = np.array([1.0, -2.0, 0.7, -0.3]), np.array([0.4, -0.5]), 0.37
    expected = np.concatenate([x[:2] + x[2:] * age + 0.5 * u * age ** 2, x[2:] + u * age])
    np.testing.assert_allclose(np.asarray(predict(x, u, age, 1.0)), expected, atol=1e-12)
    # the command is clipped to the input box, as the robot's actuators do
    big = np.asarray(predict(x, np.array([3.0, -3.0]), age, 1.0))
    np.testing.assert_allclose(big[2:], x[2:] + np.array([0.5, -0.5]) * age, atol=1e-12)
    np.testing.assert_array_equal(np.asarray(predict(x, u, -0.2, 1.0)), x)


def test_unicycle_prediction_follows_the_arc():
    predict = make_predictor(make_model("unicycle"), substeps=8)
    x, (v, w), age = np.array([0.5, 1.0, 0.3]), (0.8, 1.2), 0.4
    th = x[2] + w * age
    expected = [x[0] + v / w * (np.sin(th) - np.sin(x[2])), x[1] - v / w * (np.cos(th) - np.cos(x[2])), th]
    np.testing.assert_allclose(np.asarray(predict(x, np.array([v, w]), age, 1.0)), expected, atol=1e-6)


def _delayed_loop(delay_steps: int, compensate: bool, steps: int = 300) -> float:
    """DI closed loop in which the filter sees the state of ``delay_steps`` periods ago; min clearance."""
    world = DoubleIntegratorWorld(x0=(-6.0, 0.1, 1.2, 0.0), goal=(8.0, 0.1))
    filt = load_filter("config/double_integrator.yaml")
    predict = make_predictor(filt.spec.model)
    snap = make_snapshot(world.obstacles, 1.0, filt.spec.max_obstacles)
    xs, us = [np.array(world.x0)], [np.zeros(2)] * delay_steps
    best = np.inf
    for k in range(steps):
        seen = xs[max(k - delay_steps, 0)]
        if compensate and k >= delay_steps:
            for u_held in us[-delay_steps:]:          # the node holds one command per period: step by step
                seen = np.asarray(predict(seen, u_held, world.dt, 1.0))
        u_nom = np.clip(1.0 * (np.array([1.2, 0.0]) - xs[-1][2:]), -0.5, 0.5)
        u, _ = filt.step(seen, snap, u_nom)
        us.append(np.asarray(u))
        xs.append(world.step(xs[-1], u))
        best = min(best, world.clearance(xs[-1], 0.0))
    return best


@pytest.mark.parametrize("delay_steps", [6])
def test_compensating_the_state_age_keeps_more_clearance(delay_steps):
    plain = _delayed_loop(delay_steps, compensate=False)
    fixed = _delayed_loop(delay_steps, compensate=True)
    assert plain < 0.0                 # 0.3 s of state delay: the uncompensated filter lets it touch
    assert fixed > plain + 0.02
    assert fixed > -1e-3
