"""`plcbf-replay --ros BAG`: play a recorded episode's inputs into a live safety_filter node over ROS.

The offline replay (replay.py) re-runs the core filter; this one tests the node itself: its
subscriptions, input supervision, loop and publishers. It publishes the bag's /state, /obstacles,
/friction, /nominal_plan, /nominal_path and /nominal_cmd (those the bag has; the raw recorded CDR
bytes, in log-time order) at the recorded spacing divided by ``rate``, captures the /cmd and
/diagnostics the node publishes, pairs each answer with the nominal it answers, and compares it with
the answer recorded for that nominal (a :class:`RosReport`: the offline report's fields plus the ROS
path's). The replay's ROS side (its node, the handshake, the pacing, spawning) is replay_ros_session.py.

The node: ``spawn=True`` starts one the way plcbf-launch does, with the parameters plcbf-launch
recorded in the bag (or a params file) and ``overrides`` over them, on a private localhost DDS domain
shared with the replay; otherwise the replay talks to a node you started (``ros2 run plcbf_ros
safety_filter --ros-args --params-file ...``) on your ROS_DOMAIN_ID, in the root namespace, and that
node should be fresh (its inputs are the replay's). Either way the replay first waits until the node
subscribes to every topic it plays and has published /diagnostics.

``clock=True`` also publishes /clock from the bag's log times (the node needs ``use_sim_time: true``;
the spawned one has it): its timeouts then follow the bag's time, not the replay's wall-clock pacing.
``lockstep=True`` (default) makes every nominal wait for its answer before the replay plays on, so
with the bag's clock the node sees the recorded timing however slow this machine is; without it
(free-run) the node answers with whatever inputs had arrived, as a robot's node would, and a command
that differs is checked against the core filter on the inputs played around it (``realigned``).

Pairing: the node answers nominals in arrival order (each with one cmd; its /diagnostics carry the
``nominal`` and ``cmd`` values), so every answer goes to the first still-unanswered nominal sent with
its value, after as many as the node says it passed over (``nominal_dropped_now``, overload policy
``newest``). A recorded answer is paired the way the offline replay pairs it: with the newest earlier
arrival of its nominal value. A nominal the recording answered that gets no live answer (within
``answer_timeout`` s) is a missing output.
"""
from __future__ import annotations

import bisect
import contextlib
import json
import tempfile
from dataclasses import dataclass
from pathlib import Path
from typing import Optional

import numpy as np

from ..runtime import given
from .offline import RUN_METADATA, TOPIC_TYPES, Difference, Report, ReplayError, check_topics, recorded_source
from .session import (Answer, Session, parse_answer, play, ros_context, ros_value,  # noqa: F401
                      spawn as spawn_node, stop as stop_node, wait_ready, write_params_file)

#: what the replay plays, in the order a tick's messages have (plan and path before their command)
INPUT_TOPICS = ("/state", "/obstacles", "/friction", "/nominal_plan", "/nominal_path", "/nominal_cmd")
DEFAULT_TOL = 1e-9          # |du| per input counted as identical (see docs/replay.md)
READY_TIMEOUT_S = 300.0     # wall seconds for the node to come up (imports + JIT compile; the quadrotor is slow)
ANSWER_TIMEOUT_S = 5.0      # wall seconds after the last message (and the last answer) before giving up


@dataclass
class RosReport(Report):
    """The offline Report's fields, from a live node over ROS, plus:

    node: 'spawned' with its log, or 'external'; rate, clock: how it was played; sent_nominals: nominals
    published; answered: of those, the ones the node answered (paired by order and value); unrecorded:
    answers to nominals the recording has no ok answer for (not compared: start-up, fallbacks);
    unanswered_unrecorded: sent nominals neither the recording nor the node answered; dropped_by_node:
    nominals the node reported as overtaken (``nominal_dropped_now``); status_mismatches: compared
    commands the node answered with another status than ok; bitwise_identical: compared commands equal
    to the recorded ones to the last bit, with the same policy; cmd_messages / cmd_mismatches: /cmd
    messages received / answers whose /cmd (taken in order) does not carry the diagnostics' cmd;
    answer_ms_p50 / answer_ms_max: wall time from publishing a nominal to receiving its answer;
    realigned (free-run only): compared answers that differ from the recorded ones but that the core filter
    reproduces from inputs played around their nominal (the node answered with another snapshot: timing,
    not the filter; counted as matched), realigned_max_abs_du: their largest |du| from the recorded ones;
    lockstep: whether each nominal waited for its answer; slip_s: how far the schedule was shifted (the replay
    was descheduled, or waited in lockstep); wall_s: the playback's wall time.
    """
    node: str = ""
    rate: float = 1.0
    clock: bool = False
    sent_nominals: int = 0
    answered: int = 0
    unrecorded: int = 0
    unanswered_unrecorded: int = 0
    dropped_by_node: int = 0
    status_mismatches: int = 0
    max_status_mismatches: int = 0
    bitwise_identical: int = 0
    cmd_messages: int = 0
    cmd_mismatches: int = 0
    answer_ms_p50: Optional[float] = None
    answer_ms_max: Optional[float] = None
    lockstep: bool = False
    slip_s: float = 0.0
    realigned_max_abs_du: float = 0.0
    wall_s: float = 0.0

    @property
    def passed(self) -> bool:
        return (super().passed and self.status_mismatches <= self.max_status_mismatches
                and self.cmd_mismatches == 0)

    def summary(self, limit: int = 10) -> str:
        lines = super().summary(limit).split("\n")
        clock = "sim time from /clock" if self.clock else "wall clock"
        lines.insert(1, f"  over ROS ({self.node}, rate {self.rate:g}, {clock}):"
                        f" {self.sent_nominals} nominals sent, {self.answered} answered ({self.dropped_by_node} dropped "
                        f"by the node), {self.unrecorded} answers not in the recording, {self.status_mismatches} "
                        f"status mismatches, {self.bitwise_identical} bitwise identical, {self.cmd_mismatches} "
                        f"/cmd mismatches, {self.realigned} realigned (|du| up to {self.realigned_max_abs_du:.3g} "
                        f"from the recording), answer p50 {_ms(self.answer_ms_p50)} max {_ms(self.answer_ms_max)}, "
                        f"schedule slipped {self.slip_s:.3f} s{' (lockstep)' if self.lockstep else ''}")
        return "\n".join(lines)


def _ms(v):
    return "n/a" if v is None else f"{v:.1f} ms"


# ------------------------------------------------------------------------------------------- the bag

def read_episode(bag):
    """(messages, nominals, recorded answers, first log time): messages = [(log time ns, topic, CDR bytes)] of
    INPUT_TOPICS in log order, nominals = [(log time, value)] of /nominal_cmd, answers from /diagnostics."""
    from mcap.reader import make_reader
    from rclpy.serialization import deserialize_message
    from std_msgs.msg import Float64MultiArray

    from ..ros.bag import read_bag

    check_topics(bag)
    messages, nominals = [], []
    try:
        with open(bag, "rb") as stream:
            for _, channel, message in make_reader(stream).iter_messages(topics=list(INPUT_TOPICS),
                                                                        log_time_order=True):
                messages.append((message.log_time, channel.topic, bytes(message.data)))
                if channel.topic == "/nominal_cmd":
                    value = tuple(float(v) for v in deserialize_message(message.data, Float64MultiArray).data)
                    nominals.append((message.log_time, value))
    except Exception as exc:       # check_topics read the summary: this is a damaged message
        raise ReplayError(f"{bag}: cannot read its input messages ({type(exc).__name__}: {exc})") from None
    if not nominals:
        raise ReplayError(f"{bag} has no /nominal_cmd messages: nothing for a node to answer")
    answers, t0 = [], None
    for _topic, _type, t, msg in read_bag(bag, topics=list(TOPIC_TYPES)):
        t0 = t if t0 is None else t0
        if _topic == "/diagnostics":
            for st in msg.status:
                a = parse_answer(t, given({kv.key: kv.value for kv in st.values}))
                if a is not None:
                    answers.append(a)
    return messages, nominals, answers, t0


def pair_recorded(nominals, answers) -> list:
    """Nominal index (into ``nominals``) of each recorded answer, or None: the newest arrival of its value
    logged before the answer that no other answer took (a busy recorder can log an answer first: then the
    first free arrival). Start-up nominals sent before the node matched the planner stay unpaired."""
    by_value = {}
    for i, (_, value) in enumerate(nominals):
        by_value.setdefault(value, []).append(i)
    taken, out = set(), []
    for a in answers:
        free = [i for i in by_value.get(a.nominal, []) if i not in taken]
        before = [i for i in free if nominals[i][0] <= a.t]
        i = before[-1] if before else (free[0] if free else None)
        if i is not None:
            taken.add(i)
        out.append(i)
    return out


def pair_live(sent, answers, sent_at=None) -> tuple:
    """({nominal index: answer}, answers that fit no sent nominal). The node answers in arrival order, and
    an answer that passed over d queued older nominals says so (``nominal_dropped_now``, overload policy
    'newest'): each answer goes to the first nominal with its value at least d places after the previous
    answer's, sent (``sent_at``, the answers' clock) before the answer arrived."""
    paired, stray, k = {}, 0, 0
    for a in answers:
        fits = lambda i: sent[i] == a.nominal and (sent_at is None or sent_at[i] <= a.t)    # noqa: E731
        j = next((i for i in range(min(k + a.dropped_now, len(sent)), len(sent)) if fits(i)), None)
        if j is None:          # the count does not fit (another node's answer in between?): by value alone
            j = next((i for i in range(k, len(sent)) if fits(i)), None)
        if j is None:
            stray += 1
            continue
        paired[j] = a
        k = j + 1
    return paired, stray


# ------------------------------------------------------------------------------ the node's parameters

def node_parameters_for(bag, params_path=None, overrides=None) -> tuple:
    """(the safety_filter parameter block to spawn with, folder its relative file names are resolved from,
    where it came from): the parameters recorded in the bag, or ``params_path``'s, with ``overrides``."""
    from ..config import load_yaml, node_parameters, resolve_path
    from ..ros.bag import read_metadata

    meta = read_metadata(bag).get(RUN_METADATA)
    extra = f", with {json.dumps(overrides, sort_keys=True)}" if overrides else ""
    if params_path is None:
        if meta is None or "filter_parameters" not in meta:
            raise ReplayError(f"{bag} records no filter parameters (not written by plcbf-launch or plcbf-record, by "
                              "an older one, or with --no-params): give them with --params FILE, or start the node "
                              "yourself and leave out --spawn")
        try:
            block = json.loads(meta["filter_parameters"])
        except ValueError as exc:
            raise ReplayError(f"{bag}: the recorded filter parameters are not JSON ({exc})") from None
        base = None
        source = recorded_source(meta) + extra
    else:
        path = resolve_path(str(params_path), key="--params")
        block = dict(node_parameters(load_yaml(path, key=str(path)), "safety_filter", str(path)))
        if meta is not None and meta.get("model") and block.get("model") != meta["model"]:
            raise ReplayError(f"--params {params_path} is for model '{block.get('model')}', but the bag was recorded "
                              f"with model '{meta['model']}' (scenario {meta.get('scenario')}); leave --params out "
                              "to use the recorded parameters")
        base = block.get("config_dir") or str(path.parent)
        source = str(path) + extra
    block.update(overrides or {})
    return block, base, source


def replay_ros(bag, params=None, tol: float = DEFAULT_TOL, overrides=None, *, spawn: bool = True, rate: float = 1.0,
               clock: bool = True, max_policy_mismatches: int = 0, max_missing: int = 0,
               max_status_mismatches: int = 0, domain_id=None, ready_timeout: float = READY_TIMEOUT_S,
               answer_timeout: float = ANSWER_TIMEOUT_S, lockstep: bool = True, log_dir=None) -> RosReport:
    """Play ``bag`` into a safety_filter node over ROS and compare its answers with the recorded ones.

    spawn: start the node with the bag's parameters (``params``: a params file instead; ``overrides``:
    {key: value} over them) on a private localhost domain (``domain_id``, default derived from the pid),
    its log in ``log_dir`` (default a temporary folder); False: a node already running on ROS_DOMAIN_ID
    (or ``domain_id``). rate: playback speed (2: twice the recorded pace). clock: publish /clock from the
    bag's log times (the node needs use_sim_time: true). lockstep: each nominal waits for its answer
    (``answer_timeout`` s at most) before the replay plays on; False: free-run, strictly the recorded pace
    (a differing command is then checked against the core filter on neighbouring inputs, spawned nodes
    only). Raises ReplayError (a one-line reason) when the bag lacks its topics, a parameter does not fit,
    or the node does not come up or dies.
    """
    if not rate > 0 or not np.isfinite(rate):
        raise ReplayError(f"--rate must be a number > 0, got {rate}")
    if not spawn and (params is not None or overrides):
        raise ReplayError("--params and overrides set the parameters of a node the replay spawns: add --spawn "
                          "(a node you started has its own)")
    messages, nominals, recorded, t0 = read_episode(bag)
    block = base = None
    source = "the running node's own (external)"
    if spawn:
        block, base, source = node_parameters_for(bag, params, overrides)
    topics = sorted({topic for _, topic, _ in messages}, key=INPUT_TOPICS.index)
    with contextlib.ExitStack() as stack:
        folder = Path(log_dir or stack.enter_context(tempfile.TemporaryDirectory(prefix="replay-ros-")))
        folder.mkdir(parents=True, exist_ok=True)
        alive = lambda: None      # noqa: E731
        if spawn:
            from ..launch.cli import isolated_env

            env = isolated_env(domain_id)
            domain_id = int(env["ROS_DOMAIN_ID"])
            proc, alive = spawn_node(folder, block, base, clock, env)
            stack.callback(stop_node, proc)
        ctx = stack.enter_context(ros_context(domain_id, localhost=spawn))
        session = Session(ctx, topics, clock)
        stack.callback(session.close)
        wait_ready(session, messages, clock, ready_timeout, alive)
        sent_at, slip, wall = play(session, messages, rate, clock, len(nominals), answer_timeout, lockstep, alive)
        node = "external" if not spawn else f"spawned, log {folder / 'safety_filter.log'}" if log_dir else "spawned"
        explain = _Explainer(bag, block, base, tol) if spawn and not lockstep else None
        return _compare(bag, nominals, recorded, session, sent_at, t0,
                        RosReport(bag=str(bag), parameters=source, tolerance=tol, node=node, rate=rate, clock=clock,
                                  max_policy_mismatches=max_policy_mismatches, max_missing=max_missing,
                                  max_status_mismatches=max_status_mismatches, lockstep=lockstep,
                                  slip_s=round(slip, 3), wall_s=round(wall, 2)), explain)


def _compare(bag, nominals, recorded, session, sent_at, t0, report: RosReport, explain=None) -> RosReport:
    """Fill ``report``: each recorded ok answer against the live answer to the same nominal. ``explain(j,
    answer, bag time of the answer)``: whether the core filter reproduces a live answer that differs from
    inputs played around it (then it counts as ``realigned``, not as a difference; see _Explainer)."""
    sent = [value for _, value in nominals]
    live, _stray = pair_live(sent, session.answers, sent_at)
    rec_index = pair_recorded(nominals, recorded)
    report.sent_nominals, report.answered = len(sent), len(live)
    report.dropped_by_node = sum(a.dropped_now for a in live.values())
    report.cmd_messages = len(session.cmds)
    cmds = iter(session.cmds)      # every answer's cmd was published first, in order, among the fallbacks
    for a in session.answers:
        if next((c for c in cmds if np.array_equal(c, a.cmd)), None) is None:
            report.cmd_mismatches += 1
    delays = [(live[j].t - sent_at[j]) * 1e3 for j in live]
    if delays:
        report.answer_ms_p50, report.answer_ms_max = float(np.median(delays)), float(np.max(delays))
    played = [m for m, _ in session.published]
    bag_time = lambda a: session.published[max(0, bisect.bisect_right(played, a.t) - 1)][1]   # noqa: E731
    compared = set()
    for i, (r, j) in enumerate(zip(recorded, rec_index)):
        if not r.ok:
            continue
        if j is None:
            report.unmatched_nominal += 1
            continue
        a = live.get(j)
        if a is None:
            continue                 # counted below as a missing output
        compared.add(j)
        du = float(np.max(np.abs(a.cmd - r.cmd)))
        same = du <= report.tolerance and a.policy == r.policy and a.status == 0
        report.compared += 1
        report.selected.append(a.policy)
        report.bitwise_identical += bool(np.array_equal(a.cmd, r.cmd) and a.policy == r.policy and a.status == 0)
        if not same and explain is not None and explain(j, a, bag_time(a)):
            report.realigned += 1
            report.realigned_max_abs_du = max(report.realigned_max_abs_du, du)
            same = True
        else:
            report.max_abs_error = max(report.max_abs_error, du)
            report.policy_mismatches += a.policy != r.policy
            report.status_mismatches += a.status != 0
        report.matched += same
        if not same:
            report.differences.append(Difference(i, (r.t - t0) * 1e-9, list(r.nominal), r.cmd.tolist(),
                                                 a.cmd.tolist(), du, r.policy, a.policy, a.status))
    answered_in_bag = {j for j in rec_index if j is not None}
    report.missing_outputs = sum(j not in live for j in answered_in_bag)
    report.unrecorded = sum(j not in compared for j in live)
    report.unanswered_unrecorded = sum(j not in live and j not in answered_in_bag for j in range(len(sent)))
    return report


class _Explainer:
    """For --free-run, where the node answers with whatever inputs had arrived: does the core filter, built
    from the spawned node's parameters, reproduce a live answer from the recorded inputs played around its
    nominal? Those the replay had played when the nominal went out, then (replay._neighbours, the offline
    replay's realignment) two earlier and every later one played before the answer arrived, and one more."""

    def __init__(self, bag, block: dict, base_dir, tol: float):
        self.bag, self.block, self.base_dir, self.tol = bag, block, base_dir, tol
        self.filt = None

    def _load(self):
        from ..config import NODE_ONLY_KEYS, build_filter
        from ..precision import enable_x64
        from ..ros import conversions as conv
        from ..ros.bag import read_bag
        from .offline import _take

        enable_x64()
        filt = build_filter(dict(self.block), base_dir=self.base_dir, extra_keys=NODE_ONLY_KEYS)
        self.seq = {"/state": [], "/obstacles": [], "/friction": []}
        self.times = {k: [] for k in self.seq}
        self.at_nominal = []          # per /nominal_cmd in log order: (latest index per input, plan, path)
        latest = (None, None, 1.0, None, None)
        for topic, _, t, msg in read_bag(self.bag, topics=list(INPUT_TOPICS)):
            latest = _take(topic, msg, filt, conv, latest)
            if topic in self.seq:
                self.seq[topic].append(latest[("/state", "/obstacles", "/friction").index(topic)])
                self.times[topic].append(t)
            elif topic == "/nominal_cmd":
                self.at_nominal.append((tuple(len(v) - 1 for v in self.seq.values()), latest[3], latest[4]))
        self.filt = filt

    def _step(self, u_nom, ks, plan, path):
        from ..core.snapshot import make_snapshot

        f = self.filt
        x, obstacles = self.seq["/state"][ks[0]], self.seq["/obstacles"][ks[1]]
        mu = self.seq["/friction"][ks[2]] if ks[2] >= 0 else 1.0
        snap = make_snapshot(obstacles, mu, f.spec.max_obstacles,
                             reference_position=x[list(f.spec.model.position_indices)])
        u, info = f.step(x, snap, np.array(u_nom), plan, path)
        return np.asarray(u, float), f.policy_names[int(info.selected)], int(info.status)

    def __call__(self, j: int, answer: Answer, t_answer: int) -> bool:
        from .offline import _neighbours

        if self.filt is None:
            try:
                self._load()
            except ValueError:        # ConfigError, MessageError: the node started, but no core filter fits
                self.filt = False
        if self.filt is False or j >= len(self.at_nominal):
            return False
        latest, plan, path = self.at_nominal[j]
        if latest[0] < 0 or latest[1] < 0:
            return False
        for ks in [latest] + _neighbours(latest, self.seq, self.times, t_answer):
            u, policy, status = self._step(answer.nominal, ks, plan, path)
            if status == 0 and policy == answer.policy and float(np.max(np.abs(u - answer.cmd))) <= self.tol:
                return True
        return False
