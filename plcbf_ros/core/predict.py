"""State-age compensation: the measured state advanced to "now" with the command the robot is holding.

A state message that is ``age`` seconds old describes the robot before it executed the last
``age`` seconds of the command it was sent. Filtering that old state certifies the wrong point: the
robot is already further along. ``make_predictor(model)`` returns one jitted function

    predict(x, u, age, mu) -> x(age),   x' = f(x) + g(x) u with u held (eq. 1), RK4 in ``substeps`` steps

that the node applies before filtering (``predict_state_to_now``), with the age bounded by the
state timeout and u the last command published.

For a stale state (the stale-state rule, runtime.py) ``predict_through`` advances the last good state
through the commands published since it was received, and ``safe_action`` is the model's input that is
safe to hold once that prediction is older than the certificate's horizon.
"""
from __future__ import annotations

import jax
import jax.numpy as jnp

from ..models.base import ControlAffineModel, Env
from .rollout import integrate_step

SUBSTEPS = 4


def make_predictor(model: ControlAffineModel, substeps: int = SUBSTEPS):
    """jit(predict(x (n,), u (m,), age [s], mu) -> (n,)); a non-positive age returns x unchanged."""
    if substeps < 1:
        raise ValueError("substeps: must be >= 1")

    @jax.jit
    def predict(x, u, age, mu):
        env = Env(mu=jnp.asarray(mu, x.dtype))
        h = jnp.maximum(jnp.asarray(age, x.dtype), 0.0) / substeps
        u = jnp.clip(u, jnp.asarray(model.u_min, x.dtype), jnp.asarray(model.u_max, x.dtype))

        def body(z, _):
            return integrate_step(model, lambda s, k: u, z, 0, env, h, "rk4"), None

        out, _ = jax.lax.scan(body, x, None, length=substeps)
        return out

    return predict


def predict_through(predictor, x, t_state: float, commands, t: float, mu: float, max_step: float,
                    hold_limit: float = 0.0, safe=None):
    """The state at node time ``t`` from the state ``x`` measured at ``t_state`` and the commands published
    since: ``commands`` [(t_k, u_k)] in time order, each held from t_k until the next (the one published
    last before ``t_state`` is in force at ``t_state``; before the first command the robot is taken to hold
    the first). The piecewise-constant input is integrated segment by segment with ``predictor``
    (make_predictor), in pieces of at most ``max_step`` seconds (RK4 keeps its accuracy over a long stall).
    ``hold_limit`` > 0 with ``safe`` (x -> u): the robot's command timeout; a command is held at most that
    long after it was published, then ``safe(x)`` (re-evaluated every piece) until the next one, as a robot
    with that timeout does. Returns x unchanged when t <= t_state or there is no command."""
    import numpy as np

    x = np.asarray(x, float)
    if t <= t_state or not commands:
        return x
    times = [float(c[0]) for c in commands]
    k = max(0, int(np.searchsorted(times, t_state, side="right")) - 1)
    s = float(t_state)
    limited = hold_limit > 0 and safe is not None
    while s < t:
        end = min(t, times[k + 1]) if k + 1 < len(times) else t
        u = np.asarray(commands[k][1], float)
        held_until = times[k] + hold_limit if limited else np.inf
        while s < end:
            if s < held_until:
                h = min(max_step, end - s, held_until - s)
                x = np.asarray(predictor(x, u, h, mu), float)
            else:
                h = min(max_step, end - s)
                x = np.asarray(predictor(x, np.asarray(safe(x), float), h, mu), float)
            s += h
        k += 1
    return x


def safe_action(model, x):
    """What is safe to hold for ``model`` once no prediction can be trusted (the stale-state rule's last
    step, runtime.py): a fixed point of the dynamics or a braking law evaluated on the predicted state ``x``,
    clipped to the input box (NumPy).

    * quadrotor: zero motor-force deviation (hover thrust, no torque);
    * double_integrator: brake, a = -a_max clip(v / 0.1, -1, 1) per axis (rest at v = 0);
    * vehicle: straighten the wheel and brake, [-8 delta, 20 (-tau_max - tau)] (tau_max: the state box);
    * unicycle: stop, v = 0 and omega = 0 (clipped into the box when 0 is outside it);
    * any other model: the input closest to zero in the box.
    """
    import numpy as np

    lo, hi = np.asarray(model.u_min, float), np.asarray(model.u_max, float)
    x = np.asarray(x, float)
    name = model.name
    if name == "double_integrator":
        u = -hi * np.clip(x[2:4] / 0.1, -1.0, 1.0)
    elif name == "vehicle":
        bound = model.project(np.full(model.n, -np.inf))       # the state box's lower corner
        tau_min = float(bound[7])
        u = np.array([-8.0 * x[6], 20.0 * (tau_min - x[7])])
    else:                         # quadrotor (hover), unicycle (stop) and any other model
        u = np.zeros(len(lo))
    return np.clip(np.where(np.isfinite(u), u, 0.0), lo, hi)
