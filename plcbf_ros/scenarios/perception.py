"""A perception model for the simulated worlds: the noisy, late and biased estimates a robot really gets.

The worlds simulate the truth; a ``Perception`` turns it into what the planner and the filter receive.
At control step k, with the true state x_k, the true sensed obstacles O_k (rows x y z vx vy vz r) and the
true friction mu_k, and L = round(latency / dt), D = round(friction_delay / dt):

  state        x^_k = x_{k-L} + e_k,  e_k per state: N(0, s_j^2) (``noise: gaussian``, s_j = ``state_noise[name]``)
               or U(-s_j, s_j) (``noise: uniform``), independent over steps
  obstacles    O^_k = O_{k-L} + [d_p, d_v, b_r] per obstacle row: position and velocity errors (x, y, z; the same
               distribution with scales ``obstacle_position_noise``, ``obstacle_velocity_noise``) and a radius
               bias ``obstacle_radius_bias`` (negative: the tracker under-reports the size); the first
               ``world.n_map_obstacles`` rows (a known map) are exact. With probability ``drop_probability``
               the update is dropped and the previous O^ is delivered again (its age grows by dt)
  friction     mu^_k = mu_{k-D} + ``friction_bias``, clipped to [0.05, 2]
  (index < 0 reads step 0: at the start the robot has seen nothing older.)

``compensate_latency: true`` is the robot stack's answer to the delay (the node's ``predict_state_to_now``
for the state): x^_k is advanced through the L commands the robot applied since x_{k-L} (the filter's own
model, ``core.predict``), and each obstacle by its reported velocity times its age (the constant-velocity
prediction the filter already uses). The noise is not compensated: that is the filter's robust margin
(``position_error_bound`` and the obstacle bounds, constraints.error_margin).

Seeded: ``Perception(model, rng)``; a trial uses ``default_rng([seed, trial, PERCEPTION_STREAM])`` so the
noise does not depend on which rows run.
"""
from __future__ import annotations

import dataclasses
from typing import Mapping, Optional

import numpy as np

PERCEPTION_STREAM = 2029            # rng stream of the perception noise (independent of the layouts')
NOISES = ("gaussian", "uniform")
FRICTION_RANGE = (0.05, 2.0)


@dataclasses.dataclass(frozen=True)
class PerceptionModel:
    """Parameters of the perception model (units: m, m/s, rad, s); all zero: exact perception."""

    state_noise: Mapping[str, float] = dataclasses.field(default_factory=dict)   # by state name
    noise: str = "gaussian"
    obstacle_position_noise: float = 0.0
    obstacle_velocity_noise: float = 0.0
    obstacle_radius_bias: float = 0.0
    latency: float = 0.0
    drop_probability: float = 0.0
    friction_bias: float = 0.0
    friction_delay: float = 0.0
    compensate_latency: bool = False

    @classmethod
    def from_dict(cls, raw: Optional[Mapping], state_names) -> "PerceptionModel":
        """Validated model from a YAML mapping; raises ValueError naming the key."""
        raw = dict(raw or {})
        fields = {f.name for f in dataclasses.fields(cls)}
        unknown = sorted(set(raw) - fields)
        if unknown:
            raise ValueError(f"perception: unknown key(s) {unknown}; known: {sorted(fields)}")
        sn = dict(raw.get("state_noise") or {})
        bad = sorted(set(sn) - set(state_names))
        if bad:
            raise ValueError(f"perception.state_noise: unknown state(s) {bad}; the model's: {list(state_names)}")
        for k, v in sn.items():
            _check(f"state_noise.{k}", v)
        raw["state_noise"] = {k: float(v) for k, v in sn.items()}
        for key in ("obstacle_position_noise", "obstacle_velocity_noise", "latency", "friction_delay"):
            if key in raw:
                _check(key, raw[key])
                raw[key] = float(raw[key])
        for key in ("obstacle_radius_bias", "friction_bias"):
            if key in raw:
                _check(key, raw[key], signed=True)
                raw[key] = float(raw[key])
        p = float(raw.get("drop_probability", 0.0))
        if not (0.0 <= p < 1.0):
            raise ValueError(f"perception.drop_probability: must be in [0, 1), got {p!r}")
        raw["drop_probability"] = p
        if raw.get("noise", "gaussian") not in NOISES:
            raise ValueError(f"perception.noise: one of {NOISES}, got {raw.get('noise')!r}")
        raw["compensate_latency"] = bool(raw.get("compensate_latency", False))
        return cls(**raw)

    def scaled(self, s: float) -> "PerceptionModel":
        """Every error scaled by s >= 0 (noise scales, biases, latency, drop probability, friction delay):
        a point of a sweep over perception quality."""
        return dataclasses.replace(
            self, state_noise={k: v * s for k, v in self.state_noise.items()},
            obstacle_position_noise=self.obstacle_position_noise * s,
            obstacle_velocity_noise=self.obstacle_velocity_noise * s,
            obstacle_radius_bias=self.obstacle_radius_bias * s, latency=self.latency * s,
            drop_probability=min(self.drop_probability * s, 0.99), friction_bias=self.friction_bias * s,
            friction_delay=self.friction_delay * s)

    def to_dict(self) -> dict:
        return dataclasses.asdict(self) | {"state_noise": dict(self.state_noise)}


def _check(key, v, signed=False):
    try:
        v = float(v)
    except (TypeError, ValueError):
        raise ValueError(f"perception.{key}: must be a number, got {v!r}") from None
    if not np.isfinite(v) or (not signed and v < 0):
        raise ValueError(f"perception.{key}: must be a finite number{'' if signed else ' >= 0'}, got {v!r}")


class Perception:
    """The perception of one episode: ``observe`` once per control step, in order, with the truth; then
    ``applied(u)`` with the command the robot executed (for the latency compensation)."""

    def __init__(self, model: PerceptionModel, state_names, dt: float, rng: np.random.Generator,
                 n_map_obstacles: int = 0, predictor=None):
        self.model = model
        self.dt = float(dt)
        self.rng = rng
        self.n_map = int(n_map_obstacles)
        self.sigma = np.array([model.state_noise.get(name, 0.0) for name in state_names], float)
        self.lag = int(round(model.latency / self.dt))
        self.friction_lag = int(round(model.friction_delay / self.dt))
        if model.compensate_latency and self.lag > 0 and predictor is None:
            raise ValueError("perception.compensate_latency: needs the filter model's predictor (core.predict)")
        self.predictor = predictor            # (x, u, age, mu) -> x(age)
        self.states, self.obstacles, self.frictions, self.commands = [], [], [], []
        self.last_obstacles: Optional[np.ndarray] = None
        self.obstacle_age = 0.0               # s since the delivered obstacle rows were measured

    def _draw(self, scale, shape):
        """Zero-mean errors of the given scale; draws from the stream only where some scale is > 0."""
        scale = np.broadcast_to(np.asarray(scale, float), shape)
        if not np.any(scale > 0):
            return np.zeros(shape)
        if self.model.noise == "uniform":
            return self.rng.uniform(-1.0, 1.0, shape) * scale
        return self.rng.standard_normal(shape) * scale

    def observe(self, x, obstacles, mu):
        """(x^, O^, mu^) at this step from the true state, the true sensed obstacles and the true friction."""
        self.states.append(np.array(x, float))
        self.obstacles.append(np.array(obstacles, float).reshape(-1, 7))
        self.frictions.append(float(mu))
        k = len(self.states) - 1
        j = max(k - self.lag, 0)
        x_hat = self.states[j] + self._draw(self.sigma, self.sigma.shape)
        mu_hat = float(np.clip(self.frictions[max(k - self.friction_lag, 0)] + self.model.friction_bias,
                               *FRICTION_RANGE))
        dropped = (self.model.drop_probability > 0 and self.last_obstacles is not None
                   and self.rng.uniform() < self.model.drop_probability)
        if dropped:
            obs_hat = self.last_obstacles.copy()
            self.obstacle_age += self.dt
        else:
            obs_hat = self.obstacles[j].copy()
            noisy = np.arange(len(obs_hat)) >= self.n_map
            n = int(np.sum(noisy))
            if n:
                m = self.model
                obs_hat[noisy, 0:3] += self._draw(m.obstacle_position_noise, (n, 3))
                obs_hat[noisy, 3:6] += self._draw(m.obstacle_velocity_noise, (n, 3))
                obs_hat[noisy, 6] = np.maximum(obs_hat[noisy, 6] + m.obstacle_radius_bias, 0.0)
            self.last_obstacles = obs_hat.copy()
            self.obstacle_age = (k - j) * self.dt
        if self.model.compensate_latency:
            x_hat = self._advance(x_hat, j, k, mu_hat)
            obs_hat = obs_hat.copy()
            obs_hat[:, 0:3] += self.obstacle_age * obs_hat[:, 3:6]
        return x_hat, obs_hat, mu_hat

    def _advance(self, x, j, k, mu):
        """x measured at step j advanced through the commands applied at steps j .. k-1."""
        for i in range(j, k):
            if i < len(self.commands):
                x = np.asarray(self.predictor(x, self.commands[i], self.dt, mu), float)
        return x

    def applied(self, u):
        """The command the robot executed at this step (after ``observe``)."""
        self.commands.append(np.array(u, float))


def perception_for(model: Optional[PerceptionModel], world, rng: np.random.Generator, filter_model=None):
    """The Perception of one episode in ``world`` (None: exact perception). ``filter_model``: the model the
    latency compensation predicts with (the filter's)."""
    if model is None:
        return None
    predictor = None
    if model.compensate_latency and model.latency > 0:
        from ..core.predict import make_predictor

        predictor = _cached_predictor(filter_model, make_predictor)
    return Perception(model, world.state_names, world.dt, rng, getattr(world, "n_map_obstacles", 0), predictor)


_PREDICTORS: dict = {}


def _cached_predictor(model, make):
    key = id(model)
    if key not in _PREDICTORS:
        _PREDICTORS[key] = (model, make(model))      # the model is kept alive with its predictor
    return _PREDICTORS[key][1]
