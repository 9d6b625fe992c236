"""Input supervision around a SafetyFilter: freshness, validity and fallback (ROS-free).

The ROS node converts messages and forwards them here with the node-clock time; this class
decides what command to publish and why (a Status code plus a human-readable detail), in the
spirit of Nav2's collision monitor: stale or invalid data never yields a NaN or a crash, it
yields the configured fallback with an error reason, and good data restores normal operation.

Fallback command (``fallback_mode``):
  * ``safest_policy``: the control of the policy with the largest H_T, evaluated with the latest good
    obstacles and the nominal path while it is fresh, on a state chosen by ``stale_state_rule``:
      - ``predict`` (default): the latest good state advanced from its receipt to now through the
        commands published since (core/predict.py predict_through), so that a policy is run closed
        loop on the predicted state, never held open loop; once that prediction spans more than the
        certificate's horizon (horizon_steps x dt), the model's safe action at the predicted state
        (core/predict.py safe_action: hover, brake or stop) instead;
      - ``last_state``: the latest good state as it was received (a stale state then yields the same
        command on every call: the policy's control held open loop).
    The fixed command if no state was ever received or that evaluation fails.
  * ``command``: always the fixed ``fallback_command``.

Deadlines (DeadlineMonitor): every published command is checked against ``control_period``: an answer
later than that after its nominal was sent is a deadline miss, and no command for more than
``stall_periods`` periods is a stall (a named event with its start and length).

Clock jumps: every call carries the node time t. A time earlier than the latest one seen (sim time
looping a bag, a system clock stepped back) or later by more than ``clock_jump_threshold`` (sim time
skipping ahead; 0 disables this direction) is a jump: the state and the inputs with a timeout (their
freshness is checked) are dropped, since their stamps are on the old time line; inputs without one (a
static map published once) are kept and re-stamped. Until every dropped input has been received again the status is CLOCK_JUMP and the
fallback is published; the count and the last jump are reported (``clock_jumps``, ``last_clock_jump``).
"""
from __future__ import annotations

import collections
import dataclasses
import time
from typing import Optional

import numpy as np

from .core.snapshot import OBSTACLE_FIELDS, make_snapshot
from .core.status import Status

FALLBACK_MODES = ("safest_policy", "command")
STALE_STATE_RULES = ("predict", "last_state")
STEP_WINDOW = 1000                   # filter steps over which DeadlineMonitor's step p99 is taken
# 'filter': cmd = the filtered command; 'shadow': everything is computed and reported (Decision.shadow_u),
# but cmd carries the nominal (how a team evaluates a filter on a robot before trusting it);
# 'pass_through': no filtering, cmd = the nominal. In both, the nominal is clipped to the input box (every
# published command is inside it, whatever the mode). Input faults and a stale nominal still give the
# fallback in every mode (a NaN or missing command is never forwarded).
MODES = ("filter", "shadow", "pass_through")

LEVEL_OK, LEVEL_WARN, LEVEL_ERROR = 0, 1, 2

#: ||u - u_nom|| above which a command counts as changed (``intervening``; the launcher's interventions).
INTERVENTION_TOL = 1e-9


def level_of(status: Status) -> int:
    """OK for nominal operation; WARN for the filter's own fallbacks and for a node still waiting for its
    first nominal command (a normal state at start-up, but a planner wired to the wrong topic looks the
    same); ERROR for every input fault and internal error."""
    if status == Status.OK:
        return LEVEL_OK
    if status in (Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE, Status.WAITING_FOR_NOMINAL):
        return LEVEL_WARN
    return LEVEL_ERROR


def status_line(status: Status, detail: str) -> str:
    """'<reason>: <detail>' for a log line, without repeating the reason where the detail already starts
    with it (the filter step's details do)."""
    reason = status.reason
    if not detail or detail == reason:
        return reason
    return detail if detail.startswith(reason) else f"{reason}: {detail}"


class StatusLog:
    """Which status changes deserve a log line: a log states a transition, /diagnostics the state.

    ``update(status)`` returns 'warn' or 'error' when the status changes to a non-OK one (the reason is
    then logged once, not on every command or status tick while it lasts), 'recovered' when it returns
    to OK after one, and None otherwise.
    """

    def __init__(self):
        self.status = Status.OK

    def update(self, status: Status):
        previous, self.status = self.status, status
        if status == previous:
            return None
        level = level_of(status)
        if level == LEVEL_OK:
            return "recovered"
        return "warn" if level == LEVEL_WARN else "error"


# The detail of a filter step's status (what /diagnostics' message says; the reason is its own key).
_STEP_DETAILS = {
    Status.OK: "ok: policy '{name}'",
    Status.NO_SAFE_POLICY: "no policy certified (H_T <= 0 for all): the QP with policy '{name}', the largest H_T",
    Status.QP_INFEASIBLE: "no input in the box meets policy '{name}''s CBF constraint: its own control applied",
}


@dataclasses.dataclass
class Decision:
    """What to publish for one nominal command."""

    u: np.ndarray
    status: Status
    detail: str
    info: object = None          # FilterInfo (NumPy leaves) when a filter step ran
    solve_ms: float = 0.0
    u_nom: Optional[np.ndarray] = None
    obstacles_dropped: int = 0   # obstacles beyond max_obstacles left out of the snapshot (nearest kept)
    path_points: int = 0         # waypoints of the nominal path handed to the filter (0: none or stale)
    fallback: bool = False       # the runtime's fallback for an input problem (no QP decided this command)
    policy: Optional[int] = None  # on a fallback: the policy whose control is u (None: fallback_command)
    mode: str = "filter"         # MODES: what u is (shadow / pass_through: the nominal)
    shadow_u: Optional[np.ndarray] = None   # shadow mode: the filtered command that was NOT applied
    state_age: Optional[float] = None       # s, age of the state message at the decision (None: unstamped)
    predicted: bool = False      # the state was advanced by state_age before filtering (predict_state_to_now)
    # on a fallback, what u is: 'policy_predicted' (the policy's control at the predicted state),
    # 'policy_last_state' (at the last good state as received), 'safe_action' (the model's, past the
    # horizon), 'command' (fallback_command)
    fallback_rule: str = ""
    # header stamps (s) of the state and obstacle messages this decision used (None: unstamped or none):
    # the replay picks the very messages by them (replay/offline.py)
    state_stamp: Optional[float] = None
    obstacles_stamp: Optional[float] = None

    @property
    def level(self) -> int:
        return level_of(self.status)


def decision_values(d: Decision, u, policy_names) -> dict:
    """What /diagnostics reports about the command ``u`` published for Decision ``d``.

    ``selected_policy``: the certified backup whose constraint the QP used (a filter step), or on a
    fallback the policy whose control was published ('fallback_command': the fixed command).
    ``intervening``: whether ``u`` differs from the nominal (True when there is no usable nominal).
    ``qp_feasible`` and ``verify_scale`` are 'n/a' on a fallback: no QP decided that command.
    """
    info = d.info
    if d.fallback:
        selected = "fallback_command" if d.policy is None else policy_names[int(d.policy)]
    elif d.mode == "pass_through":
        selected = "n/a"             # nothing was filtered
    elif info is not None:
        selected = policy_names[int(info.selected)]
    else:                        # internal error before any step: the fixed command
        selected = "fallback_command"
    norm = None if d.u_nom is None else float(np.linalg.norm(np.asarray(u, float) - d.u_nom))
    values = {"selected_policy": selected,
              "intervening": norm is None or norm > INTERVENTION_TOL,
              "intervention_norm": "n/a" if norm is None else norm,
              "fallback": bool(d.fallback)}
    step = info is not None and not d.fallback
    values["qp_feasible"] = bool(info.qp_feasible) if step else "n/a"
    values["verify_scale"] = float(info.verify_scale) if step else "n/a"
    values["mode"] = d.mode
    if d.shadow_u is not None:       # shadow: what the filter would have done, and whether it would intervene
        values["shadow_cmd"] = [float(v) for v in d.shadow_u]
        values["shadow_intervening"] = d.u_nom is None or bool(
            np.linalg.norm(np.asarray(d.shadow_u) - d.u_nom) > INTERVENTION_TOL)
    if d.fallback:
        values["fallback_rule"] = d.fallback_rule or "command"
    values["state_age_s"] = "n/a" if d.state_age is None else float(d.state_age)
    values["state_predicted"] = bool(d.predicted)
    values["state_stamp"] = "n/a" if d.state_stamp is None else float(d.state_stamp)
    values["obstacles_stamp"] = "n/a" if d.obstacles_stamp is None else float(d.obstacles_stamp)
    return values


# Every key of the safety filter's /diagnostics values, in the order published, besides one
# ``H.<policy>`` and one ``volume.<policy>`` per policy (diagnostic_keys). Every message carries all of
# them, a command answer or a status-timer tick alike; a key without a value in a message reads 'n/a'
# (a monitor's rows keep their places; given() takes the 'n/a' out again for a reader).
DIAGNOSTIC_KEYS = (
    "status_code", "reason", "method", "active", "nominal_dropped", "messages_unreadable", "clock_jumps",
    "last_clock_jump",
    # runtime.DeadlineMonitor: cumulative, then per command
    "deadline_misses", "periods_without_cmd", "longest_cmd_gap_ms", "stalls", "step_ms_p99", "last_stall",
    "control_period_s", "cmd_gap_ms", "stall_s", "stall_start_s", "deadline_met", "answer_age_ms",
    # decision_values
    "selected_policy", "intervening", "intervention_norm", "fallback", "qp_feasible", "verify_scale", "mode",
    "shadow_cmd", "shadow_intervening", "fallback_rule", "state_age_s", "state_predicted", "state_stamp",
    "obstacles_stamp",
    # the nominal counters of an answer (nodes/safety_filter_body.py _count_nominals)
    "nominal_received", "nominal_dropped_now", "nominal_rate_hz", "answer_rate_hz",
    # a filter step's
    "obstacles_dropped", "path_points", "solve_time_ms", "node_latency_ms", "no_safe_policy",
    "cmd", "nominal",
)
NOT_GIVEN = "n/a"


def diagnostic_keys(policy_names) -> tuple:
    """DIAGNOSTIC_KEYS and the per-policy ones (``H.<name>``, ``volume.<name>``), in the order published."""
    i = DIAGNOSTIC_KEYS.index("cmd")
    return (DIAGNOSTIC_KEYS[:i] + tuple(f"H.{n}" for n in policy_names) + tuple(f"volume.{n}" for n in policy_names)
            + DIAGNOSTIC_KEYS[i:])


def every_key(values: dict, keys) -> dict:
    """``values`` on the key set ``keys`` (diagnostic_keys): in that order, 'n/a' where a key has no value.
    A key outside ``keys`` is kept at the end (a new key missing from DIAGNOSTIC_KEYS; the tests catch it)."""
    out = {k: values.get(k, NOT_GIVEN) for k in keys}
    out.update((k, v) for k, v in values.items() if k not in out)
    return out


def given(values: dict) -> dict:
    """The values of one /diagnostics status that are given ('n/a' left out): what a reader tests keys on
    (``"cmd" in given(v)``: a published command)."""
    return {k: v for k, v in values.items() if v != NOT_GIVEN}


def mode_level(mode: str, status: Status) -> int:
    """Diagnostics level: the status's, raised to WARN while the node is not filtering."""
    return max(level_of(status), LEVEL_WARN if mode != "filter" else LEVEL_OK)


@dataclasses.dataclass(frozen=True)
class Plausibility:
    """Physical bounds of finite inputs (node parameters of the same names; 0 or inf disables a bound).

    A state whose position coordinates exceed ``position_max`` [m] in magnitude or whose velocity states
    (model.velocity_indices) have a norm above ``speed_max``; an obstacle with radius <= 0 or above
    ``obstacle_radius_max``, or a speed above ``obstacle_speed_max``; a friction estimate outside
    [friction_min, friction_max]: each is rejected with a reason naming the field, and the fallback is
    published. The defaults never reject the shipped scenarios' data (highway x < 200 m, speeds < 25 m/s,
    obstacle radii <= 2 m, friction 0.25-1).
    """

    position_max: float = 1.0e4
    speed_max: float = 200.0
    obstacle_radius_max: float = 100.0
    obstacle_speed_max: float = 200.0
    friction_min: float = 0.01
    friction_max: float = 3.0

    def __post_init__(self):
        for f in dataclasses.fields(self):
            v = getattr(self, f.name)
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v >= 0:
                raise ValueError(f"{f.name}: must be a number >= 0, got {v!r}")
        if not self.friction_min <= self.friction_max:
            raise ValueError(f"friction_min: must be <= friction_max ({self.friction_max}), got {self.friction_min}")

    @staticmethod
    def _on(bound: float) -> bool:
        return 0.0 < bound < np.inf

    def state_problem(self, x, names, position_indices, velocity_indices):
        """None, or why the (finite) state is implausible."""
        if self._on(self.position_max):
            for i in position_indices:
                if abs(x[i]) > self.position_max:
                    return f"{names[i]} = {x[i]:.6g} m is beyond +-{self.position_max:g} m (position_max)"
        if self._on(self.speed_max) and len(velocity_indices):
            speed = float(np.linalg.norm(np.asarray(x)[list(velocity_indices)]))
            if speed > self.speed_max:
                return f"speed {speed:.6g} is above speed_max {self.speed_max:g}"
        return None

    def obstacle_problem(self, obs):
        """None, or why the (finite) obstacle array (M, 7) is implausible (the first offending row).

        Vectorised: it runs on every obstacle message (73 rows in the warehouse)."""
        obs = np.asarray(obs, float).reshape(-1, 7)
        if not len(obs):
            return None
        r, speed = obs[:, 6], np.linalg.norm(obs[:, 3:6], axis=1)
        checks = [(~(r > 0), lambda j: f"radius {r[j]:.6g} of obstacle {j} is not > 0")]   # NaN too
        if self._on(self.obstacle_radius_max):
            checks.append((r > self.obstacle_radius_max, lambda j: f"radius {r[j]:.6g} of obstacle {j} is above "
                                                                   f"obstacle_radius_max {self.obstacle_radius_max:g}"))
        if self._on(self.obstacle_speed_max):
            checks.append((speed > self.obstacle_speed_max, lambda j: f"speed {speed[j]:.6g} of obstacle {j} is above "
                                                                      f"obstacle_speed_max {self.obstacle_speed_max:g}"))
        if self._on(self.position_max):
            checks.append((np.any(np.abs(obs[:, 0:3]) > self.position_max, axis=1),
                           lambda j: f"position of obstacle {j} is beyond +-{self.position_max:g} m (position_max)"))
        bad = np.stack([c for c, _ in checks])                 # (checks, M)
        rows = np.flatnonzero(bad.any(axis=0))
        if not len(rows):
            return None
        j = int(rows[0])
        return checks[int(np.argmax(bad[:, j]))][1](j)

    def friction_problem(self, mu: float):
        if not self.friction_min <= mu <= self.friction_max:
            return f"friction {mu:.6g} is outside [friction_min, friction_max] = [{self.friction_min:g}, " \
                   f"{self.friction_max:g}]"
        return None


@dataclasses.dataclass
class _Input:
    value: object = None          # last good value
    stamp: Optional[float] = None  # time of the last good value
    fault: Optional[Status] = None  # fault of the most recent message, cleared by a good one
    detail: str = ""


class FilterRuntime:
    """Keeps the latest inputs and turns each nominal command into a safe Decision.

    Args:
      safety_filter: a core SafetyFilter.
      timeouts: seconds per input ('state', 'obstacles', 'friction', 'nominal'); 0 disables.
        With obstacles/friction timeout 0 and no message yet, no obstacles / default friction.
      fallback_mode: see module docstring. fallback_command: (m,) finite.

    The nominal plan and path are optional companions of the nominal command: the newest of each
    is used while it is at most nominal_timeout old (no timeout: always), else the filter runs
    without it (a stale path makes the waypoint policies stop, core behaviour).
    """

    def __init__(self, safety_filter, timeouts: dict, fallback_mode: str = "safest_policy",
                 fallback_command=None, default_friction: float = 1.0, mode: str = "filter",
                 predict_state: bool = False, plausibility: Optional[Plausibility] = None,
                 clock_jump_threshold: float = 0.0, stale_state_rule: str = "predict",
                 robot_cmd_timeout: float = 0.0):
        if stale_state_rule not in STALE_STATE_RULES:
            raise ValueError(f"stale_state_rule: unknown '{stale_state_rule}' (known: {list(STALE_STATE_RULES)})")
        if mode not in MODES:
            raise ValueError(f"mode: unknown '{mode}' (known: {list(MODES)})")
        if fallback_mode not in FALLBACK_MODES:
            raise ValueError(f"fallback_mode: unknown '{fallback_mode}' (known: {list(FALLBACK_MODES)})")
        for k, v in timeouts.items():
            if k not in ("state", "obstacles", "friction", "nominal"):
                raise ValueError(f"{k}_timeout: unknown input")
            if not v >= 0:
                raise ValueError(f"{k}_timeout: must be >= 0 (0 disables), got {v}")
        if not clock_jump_threshold >= 0:
            raise ValueError(f"clock_jump_threshold: must be >= 0 (0: forward jumps not detected), got "
                             f"{clock_jump_threshold}")
        self.filter = safety_filter
        self.m = safety_filter.m
        self.clock_jump_threshold = float(clock_jump_threshold)
        self.clock_jumps = 0                 # jumps seen so far
        self.last_clock_jump = ""            # description of the latest one
        self._latest_t: Optional[float] = None
        self._awaiting: tuple = ()           # inputs dropped by the latest jump and not received since
        self._jump_note = ""
        self.timeouts = {"state": 0.0, "obstacles": 0.0, "friction": 0.0, "nominal": 0.0, **timeouts}
        self.fallback_mode = fallback_mode
        fb = np.zeros(self.m) if fallback_command is None else np.asarray(fallback_command, float).reshape(-1)
        if fb.shape != (self.m,) or not np.all(np.isfinite(fb)):
            raise ValueError(f"fallback_command: must be {self.m} finite numbers")
        lo, hi = np.asarray(safety_filter.params.u_min), np.asarray(safety_filter.params.u_max)
        self.fallback_command = np.clip(fb, lo, hi)
        self._u_lo, self._u_hi = np.asarray(lo, float), np.asarray(hi, float)
        self.default_friction = float(default_friction)
        self.inputs = {k: _Input() for k in ("state", "obstacles", "friction", "plan", "path")}
        self.obstacles_dropped = 0      # of the last snapshot built
        self.last_nominal_stamp: Optional[float] = None
        self.last_decision: Optional[Decision] = None
        self.mode = mode
        self.plausibility = Plausibility() if plausibility is None else plausibility
        self.state_stamp: Optional[float] = None    # header stamp of the last good state (None: unstamped)
        self.obstacles_stamp: Optional[float] = None    # and of the last good obstacle set
        self.predictor = None
        self.stale_state_rule = stale_state_rule
        if not (np.isfinite(robot_cmd_timeout) and robot_cmd_timeout >= 0):
            raise ValueError(f"robot_cmd_timeout: must be a finite number >= 0 s, got {robot_cmd_timeout!r}")
        self.robot_cmd_timeout = float(robot_cmd_timeout)    # the robot's: commands held at most this long
        spec = safety_filter.spec
        self.horizon_s = float(getattr(spec, "horizon_steps", 0) * getattr(spec, "dt", 0.0)) or np.inf
        # (node time, command) of every command decided since shortly before the last good state
        self.sent: collections.deque = collections.deque()
        if predict_state or (fallback_mode == "safest_policy" and stale_state_rule == "predict"
                             and hasattr(spec.model, "f")):
            from .core.predict import make_predictor

            self.predictor = make_predictor(safety_filter.spec.model)
            x0 = np.zeros(safety_filter.spec.model.n)
            self.predictor(x0, np.zeros(self.m), 0.0, 1.0)       # compile now, not on the first command
        self.predict_state = bool(predict_state)

    # ----------------------------------------------------------------------------- time
    def _clock(self, t: float) -> None:
        """Note node time t; a jump (see the module docstring) drops the timed inputs."""
        last = self._latest_t
        if last is None or t == last:
            self._latest_t = t
            return
        back = t < last
        if not back and not (self.clock_jump_threshold > 0 and t - last > self.clock_jump_threshold):
            self._latest_t = t
            return
        self._latest_t = t
        self.clock_jumps += 1
        dropped = []
        for key, inp in self.inputs.items():
            timed = self.timeouts.get(key if key in self.timeouts else "nominal", 0.0) > 0
            if inp.value is None and inp.fault is None:
                continue
            if timed or key == "state":
                self.inputs[key] = _Input()
                dropped.append(key)
            else:
                inp.stamp = t                 # untimed (e.g. a static map): kept on the new time line
        if "state" in dropped:
            self.state_stamp = None
        if "obstacles" in dropped:
            self.obstacles_stamp = None
        if self.last_nominal_stamp is not None:
            self.last_nominal_stamp = t      # the nominal timeout counts from the jump
        self.last_clock_jump = (f"time jumped {'back' if back else 'ahead'} {abs(t - last):.3f} s "
                                f"({last:.3f} -> {t:.3f} s)")
        self._awaiting = tuple(k for k in dropped if k in ("state", "obstacles", "friction"))
        self._jump_note = f"{self.last_clock_jump}: inputs from before it dropped ({', '.join(dropped) or 'none'})"

    # ----------------------------------------------------------------------------- inputs
    def _good(self, key, value, t):
        inp = self.inputs[key]
        inp.value, inp.stamp, inp.fault, inp.detail = value, t, None, ""
        if key in self._awaiting:
            self._awaiting = tuple(k for k in self._awaiting if k != key)

    def _bad(self, key, status: Status, detail: str):
        inp = self.inputs[key]
        inp.fault, inp.detail = status, detail

    def on_state(self, x, t: float, stamp: Optional[float] = None):
        """A good state received at node time t; ``stamp``: its header time on the same clock (None or
        <= 0: unstamped, its age is unknown)."""
        self._clock(t)
        x = np.asarray(x, float)
        model = self.filter.spec.model
        names = getattr(model, "state_names", None) or [f"x[{i}]" for i in range(len(x))]
        why = self.plausibility.state_problem(x, names, getattr(model, "position_indices", ()),
                                              getattr(model, "velocity_indices", ()))
        if why is not None:
            self._bad("state", Status.IMPLAUSIBLE_STATE, why)
            return
        self._good("state", x, t)
        self.state_stamp = None if stamp is None or stamp <= 0 else float(stamp)

    def state_age(self, t: float) -> Optional[float]:
        return None if self.state_stamp is None else t - self.state_stamp

    def _state_now(self, t: float):
        """(state to filter, its age, predicted?): with predict_state the state advanced by its age
        (clipped to [0, state_timeout]) under the last command published (core/predict.py)."""
        x, age = self.inputs["state"].value, self.state_age(t)
        if not self.predict_state or age is None or self.last_decision is None:
            return x, age, False
        bound = self.timeouts["state"] if self.timeouts["state"] > 0 else np.inf
        a = float(np.clip(age, 0.0, bound))
        if a == 0.0:
            return x, age, False
        mu = self.inputs["friction"].value
        xp = np.asarray(self.predictor(x, np.asarray(self.last_decision.u, float), a,
                                       self.default_friction if mu is None else mu))
        return (xp, age, True) if np.all(np.isfinite(xp)) else (x, age, False)

    def on_obstacles(self, obstacles, t: float, stamp: Optional[float] = None):
        """A cloud received at node time t; ``stamp``: its header time (None or <= 0: unstamped)."""
        self._clock(t)
        obs = np.asarray(obstacles, float).reshape(-1, 7)
        bad = ~np.isfinite(obs)
        if bad.any():            # the whole message is refused: dropping the row would hide an obstacle
            j, k = (int(i) for i in np.argwhere(bad)[0])
            self._bad("obstacles", Status.NONFINITE_SNAPSHOT,
                      f"{OBSTACLE_FIELDS[k]} of obstacle {j} is {obs[j, k]} (non-finite); message rejected")
            return
        why = self.plausibility.obstacle_problem(obs)
        if why is not None:
            self._bad("obstacles", Status.BAD_CLOUD, why)
            return
        self._good("obstacles", obs, t)
        self.obstacles_stamp = None if stamp is None or stamp <= 0 else float(stamp)

    def on_friction(self, mu: float, t: float):
        self._clock(t)
        if not np.isfinite(mu) or mu <= 0:
            self._bad("friction", Status.NONFINITE_SNAPSHOT, f"friction {mu} is not a positive finite number")
        elif (why := self.plausibility.friction_problem(float(mu))) is not None:
            self._bad("friction", Status.IMPLAUSIBLE_FRICTION, why)
        else:
            self._good("friction", float(mu), t)

    def on_plan(self, plan, t: float):
        self._clock(t)
        self._good("plan", np.asarray(plan, float), t)

    def on_path(self, path, t: float):
        """The nominal planner's waypoints (W, d), oldest first, current target last."""
        from .methods.base import as_path

        self._clock(t)
        self._good("path", as_path(path, len(self.filter.spec.model.position_indices)), t)

    def on_input_error(self, key: str, status: Status, detail: str):
        """A message on input ``key`` could not be used (bad names, size, cloud, non-finite)."""
        self._bad(key, status, detail)

    # ----------------------------------------------------------------------------- checks
    def _stale(self, key, t) -> bool:
        timeout = self.timeouts[key]
        stamp = self.inputs[key].stamp
        return timeout > 0 and (stamp is None or t - stamp > timeout)

    def input_problem(self, t: float):
        """(Status, detail) of the first problem with state/obstacles/friction, or None."""
        if self._awaiting:
            return Status.CLOCK_JUMP, f"{self._jump_note}; waiting for {', '.join(self._awaiting)}"
        st = self.inputs["state"]
        if st.fault is not None:
            return st.fault, f"state: {st.detail}"
        if st.value is None:
            return Status.NO_STATE, "no state received yet"
        if self._stale("state", t):
            return Status.STALE_STATE, f"state is {t - st.stamp:.3f} s old (state_timeout {self.timeouts['state']} s)"
        for key, stale in (("obstacles", Status.STALE_OBSTACLES), ("friction", Status.STALE_FRICTION)):
            inp = self.inputs[key]
            if inp.fault is not None:
                return inp.fault, f"{key}: {inp.detail}"
            if self._stale(key, t):
                age = "never received" if inp.stamp is None else f"{t - inp.stamp:.3f} s old"
                return stale, f"{key} {age} ({key}_timeout {self.timeouts[key]} s)"
        return None

    def _snapshot(self):
        obs = self.inputs["obstacles"].value
        mu = self.inputs["friction"].value
        x = self.inputs["state"].value
        pos = None if x is None else x[list(self.filter.spec.model.position_indices)]
        self.obstacles_dropped = 0 if obs is None else max(0, len(obs) - self.filter.spec.max_obstacles)
        return make_snapshot(obs, self.default_friction if mu is None else mu, self.filter.spec.max_obstacles,
                             reference_position=pos)

    def _companion(self, key, t):
        """The newest plan or path, or None when there is none or it is older than nominal_timeout."""
        inp = self.inputs[key]
        if inp.value is None or (self.timeouts["nominal"] > 0 and t - inp.stamp > self.timeouts["nominal"]):
            return None
        return inp.value

    def _plan(self, t):
        return self._companion("plan", t)

    def _path(self, t):
        return self._companion("path", t)

    # ---------------------------------------------------------------------------- decisions
    def fallback(self, status: Status, detail: str, u_nom=None, t: Optional[float] = None) -> Decision:
        """The fallback Decision for an input problem.

        ``t``: the time of the decision; the safest-policy evaluation then sees the nominal path
        if it is fresh (the waypoint policies follow it, as in the normal step).
        """
        u = self.fallback_command
        info, ms, policy = None, 0.0, None
        reset = getattr(self.filter, "reset", None)
        if reset is not None:
            reset()          # a fallback breaks any commitment (gatekeeper's trajectory is no longer followed)
        x = self.inputs["state"].value
        path = None if t is None else self._path(t)
        dropped = 0
        rule = "command"
        if self.fallback_mode == "safest_policy" and x is not None:
            try:
                t0 = time.perf_counter()
                x, rule = self._fallback_state(t)
                if rule == "safe_action":
                    from .core.predict import safe_action

                    u = safe_action(self.filter.spec.model, x)
                    detail = (f"{detail}; the last good state is {t - self.inputs['state'].stamp:.3f} s old, past the "
                              f"certificate's horizon {self.horizon_s:g} s: the model's safe action")
                    return Decision(self._finite(u), status, detail, None, (time.perf_counter() - t0) * 1e3, u_nom,
                                    fallback=True, fallback_rule=rule)
                snap = self._snapshot()
                dropped = self.obstacles_dropped
                if hasattr(self.filter, "step_with_state"):
                    # a method with a commitment (gatekeeper): evaluate without committing to the fallback
                    _, info, _ = self.filter.step_with_state(self.filter.state, x, snap, self.fallback_command,
                                                             None, path)
                else:
                    _, info = self.filter.step(x, snap, self.fallback_command, None, path)
                ms = (time.perf_counter() - t0) * 1e3
                best = int(np.argmax(info.H))
                cand = np.asarray(info.u_policy)[best]
                if np.all(np.isfinite(cand)):
                    u, policy = cand, best
                else:
                    rule = "command"
            except Exception as exc:  # never let the fallback itself fail
                detail = f"{detail}; safest-policy fallback failed ({exc!r}), fixed command used"
                info, rule = None, "command"
        return Decision(self._finite(u), status, detail, info, ms, u_nom, dropped,
                        0 if path is None or info is None else min(len(path), self.filter.spec.max_path),
                        fallback=True, policy=policy, fallback_rule=rule)

    def _fallback_state(self, t: Optional[float]):
        """(state, rule) for the safest-policy fallback (the stale-state rule, module docstring).

        'predict': the last good state advanced from its receipt (node time) to ``t`` through the commands
        decided since (``sent``); 'safe_action' when that spans more than the horizon (the predicted state
        is returned for the model's braking law); a non-finite prediction falls back to the received state."""
        st = self.inputs["state"]
        if self.stale_state_rule == "last_state" or t is None or st.stamp is None or self.predictor is None:
            return st.value, "policy_last_state"
        from .core.predict import predict_through, safe_action

        mu = self.inputs["friction"].value
        model = self.filter.spec.model
        xp = predict_through(self.predictor, st.value, st.stamp, list(self.sent), t,
                             self.default_friction if mu is None else mu, getattr(self.filter.spec, "dt", 0.05),
                             hold_limit=self.robot_cmd_timeout, safe=lambda xk: safe_action(model, xk))
        if not np.all(np.isfinite(xp)):
            return st.value, "policy_last_state"
        return xp, ("safe_action" if t - st.stamp > self.horizon_s else "policy_predicted")

    def _note_sent(self, d: Decision, t: float) -> None:
        """Remember the command decided at ``t`` (what predict_through integrates); forget the ones that ended
        before the last good state was received."""
        sent = self.sent
        if sent and t < sent[-1][0]:          # the clock went back: the old time line is of no use
            sent.clear()
        sent.append((t, np.asarray(d.u, float).copy()))
        stamp = self.inputs["state"].stamp
        while len(sent) > 1 and stamp is not None and sent[1][0] <= stamp:
            sent.popleft()
        while len(sent) > 10000:              # a state that never comes: bounded memory
            sent.popleft()

    def _boxed(self, u):
        """The nominal as published by the unfiltered modes: finite (else the fallback) and clipped to the box."""
        u = self._finite(u)
        return np.clip(u, self._u_lo, self._u_hi)

    def _finite(self, u):
        u = np.asarray(u, float).reshape(-1)
        if u.shape != (self.m,) or not np.all(np.isfinite(u)):
            return self.fallback_command.copy()
        return u

    def on_nominal(self, u_nom, t: float) -> Decision:
        """One nominal command received at time t (``u_nom`` None: unusable message), in the current mode."""
        self._clock(t)
        self.last_nominal_stamp = t
        problem = self.input_problem(t)
        if problem is not None:
            d = self.fallback(*problem, u_nom=u_nom, t=t)
        elif self.mode == "pass_through":
            if u_nom is None:
                d = self.fallback(Status.NONFINITE_NOMINAL, "pass-through: nominal command unusable", t=t)
            else:
                u = np.asarray(u_nom, float)
                d = Decision(self._boxed(u), Status.OK, "pass-through: not filtering", None, 0.0, u,
                             state_age=self.state_age(t))
        else:
            bad_nominal = u_nom is None
            u_in = np.full(self.m, np.nan) if bad_nominal else np.asarray(u_nom, float)
            path = self._path(t)
            try:
                t0 = time.perf_counter()
                snap = self._snapshot()
                x, age, predicted = self._state_now(t)
                u, info = self.filter.step(x, snap, u_in, self._plan(t), path)
                ms = (time.perf_counter() - t0) * 1e3
                status = Status(int(info.status))
                name = self.filter.policy_names[int(info.selected)]
                detail = _STEP_DETAILS.get(status, status.reason).format(name=name)
                if bad_nominal and status != Status.OK:
                    detail = "nominal command unusable (size or non-finite); selected policy's control applied"
                d = Decision(self._finite(u), status, detail, info, ms, None if bad_nominal else u_in,
                             self.obstacles_dropped, 0 if path is None else min(len(path), self.filter.spec.max_path),
                             state_age=age, predicted=predicted)
                if self.mode == "shadow" and not bad_nominal:
                    d.shadow_u, d.u = d.u, self._boxed(u_in)
            except Exception as exc:
                d = self.fallback(Status.INTERNAL_ERROR, f"filter step raised {exc!r}", u_nom, t)
        d.mode = self.mode
        d.state_stamp, d.obstacles_stamp = self.state_stamp, self.obstacles_stamp
        self.last_decision = d
        self._note_sent(d, t)
        return d

    def periodic(self, t: float):
        """For the status timer: (Decision or None, Status, detail).

        Returns a fallback Decision to publish when the nominal command has timed out.
        """
        self._clock(t)
        if self.timeouts["nominal"] > 0 and (self.last_nominal_stamp is None
                                             or t - self.last_nominal_stamp > self.timeouts["nominal"]):
            if self.last_nominal_stamp is None:      # idle, not a fault: nothing to publish yet
                problem = self.input_problem(t)
                note = "" if problem is None else f" (meanwhile: {status_line(*problem)})"
                return None, Status.WAITING_FOR_NOMINAL, f"waiting for the first nominal command{note}"
            d = self.fallback(Status.STALE_NOMINAL,
                              f"nominal is {t - self.last_nominal_stamp:.3f} s old "
                              f"(nominal_timeout {self.timeouts['nominal']} s)", t=t)
            self._note_sent(d, t)
            return d, d.status, d.detail
        problem = self.input_problem(t)
        if problem is not None:
            return None, problem[0], problem[1]
        if self.last_decision is not None:
            return None, self.last_decision.status, self.last_decision.detail
        return None, Status.OK, "ready"


@dataclasses.dataclass
class Stall:
    """No command for longer than ``stall_periods`` control periods: from ``start`` (node time of the last
    command before it) for ``length`` seconds, ended by the command published at start + length."""

    start: float
    length: float

    def describe(self) -> str:
        return f"no command for {self.length:.3f} s from t = {self.start:.3f} s (node clock)"


class DeadlineMonitor:
    """Per published command: whether it met the deadline, the gap since the previous one, stalls, and the
    filter step's p99 (ROS-free; the node feeds it node-clock times).

    Args:
      control_period: the deadline [s] (> 0): an answer published more than this after its nominal
        command was sent misses it, and so does every nominal skipped unanswered (overload_policy
        'newest') that was older than this when the answer went out.
      stall_periods: k; a gap between two published commands longer than k x control_period is a stall.
      keepalive: s, the status timer's period: a gap that ends at, or starts from, a command of the status
        timer (the nominal was stale; the timer repeats the fallback this often) is less this much when it
        is judged a stall, so a silent planner is not taken for a stalled filter, while a frozen filter (its
        timer late too) still is. A gap in the nominal stream with nominal_timeout 0 (no timer commands)
        reads as a stall: the robot got no command.

    ``periods_without_cmd`` counts the control periods that passed with no new command, round(gap / period)
    - 1 per gap, whatever the cause (a frozen filter or a silent planner): what the robot lived through. A
    frozen process cannot count the nominals its middleware never delivered (a publisher keeps only its
    history depth for a reader that does not answer), but the gap shows them.
    """

    def __init__(self, control_period: float, stall_periods: float = 5.0, window: int = STEP_WINDOW,
                 keepalive: float = 0.0):
        for key, v in (("control_period", control_period), ("stall_periods", stall_periods)):
            if isinstance(v, bool) or not isinstance(v, (int, float)) or not v > 0 or not np.isfinite(v):
                raise ValueError(f"{key}: must be a finite number > 0, got {v!r}")
        if stall_periods < 1:
            raise ValueError(f"stall_periods: must be >= 1 (a gap of one period is on time), got {stall_periods}")
        self.period, self.stall_periods = float(control_period), float(stall_periods)
        self.commands = self.answers = self.deadline_misses = self.periods_without_cmd = 0
        self.longest_gap = 0.0
        self.stalls: list = []
        self.keepalive = float(keepalive)
        self._last: Optional[float] = None
        self._last_timer = False
        self._steps: collections.deque = collections.deque(maxlen=int(window))

    @property
    def stall_after(self) -> float:
        return self.stall_periods * self.period

    def on_command(self, t_pub: float, sent: Optional[float] = None, skipped_sent=(), step_ms=None) -> dict:
        """One command published at ``t_pub``. ``sent``: when the nominal it answers was sent (None: a
        command of the status timer, no deadline of its own); ``skipped_sent``: when each nominal skipped for
        it was sent; ``step_ms``: the filter step's time. Returns the /diagnostics values of this command."""
        self.commands += 1
        gap = None if self._last is None or t_pub < self._last else t_pub - self._last
        values = {"control_period_s": self.period}
        timer = sent is None
        if gap is not None:
            values["cmd_gap_ms"] = gap * 1e3
            self.longest_gap = max(self.longest_gap, gap)
            self.periods_without_cmd += max(0, int(np.floor(gap / self.period + 0.5)) - 1)
            late = gap - (self.keepalive if timer or self._last_timer else 0.0)
            if late > self.stall_after:
                stall = Stall(self._last, gap)
                self.stalls.append(stall)
                values.update(stall_s=gap, stall_start_s=stall.start)
        self._last, self._last_timer = t_pub, timer
        if sent is not None:
            self.answers += 1
            age = max(0.0, t_pub - float(sent))
            met = age <= self.period
            self.deadline_misses += (not met) + sum(t_pub - float(s) > self.period for s in skipped_sent)
            values.update(deadline_met=met, answer_age_ms=age * 1e3)
        if step_ms is not None and np.isfinite(step_ms):
            self._steps.append(float(step_ms))
        values.update(self.totals())
        return values

    def totals(self) -> dict:
        """The cumulative values every /diagnostics message carries."""
        values = {"deadline_misses": self.deadline_misses, "periods_without_cmd": self.periods_without_cmd,
                  "longest_cmd_gap_ms": self.longest_gap * 1e3,
                  "stalls": len(self.stalls),
                  "step_ms_p99": float(np.percentile(self._steps, 99)) if self._steps else "n/a"}
        if self.stalls:
            values["last_stall"] = self.stalls[-1].describe()
        return values
