"""`plcbf-replay <run.mcap>`: re-run the core filter over a recorded episode and compare commands.

Walks the bag in log-time order keeping the latest state, obstacles, friction, plan and path (as the
node's input supervision would), runs SafetyFilter.step on every nominal command, and compares
with the command the node reported for that same nominal in its /diagnostics (status ok; fallbacks
depend on the node's input timing, not on the filter). The filter is a pure function of its
inputs, so a replay reproduces the node unless the bag's message order differs from what the node
saw (recorder and node receive independently; see compare). Prints a summary, the commands that
differ (a readable diff: which, by how much, which policies) and one JSON line; Report is the API.

The filter's parameters: those recorded in the bag (MCAP metadata record ``plcbf_ros.run``, the
node's parameters with the library inlined: written by ``plcbf-launch`` from its params file, with the
scenario, or by ``plcbf-record`` from the running node's parameter services), or ``--params FILE``,
which wins over them. A bag that does not fit the parameters is a one-line error (exit code 2).
"""
from __future__ import annotations

import bisect
import itertools
import json
from dataclasses import asdict, dataclass, field
from typing import Optional

import numpy as np

from ..launch.metadata import RUN_METADATA
from ..runtime import given


class ReplayError(ValueError):
    """The bag and the parameters do not fit (or one of them cannot be read); a one-line message."""


#: The topics the replay reads and their types; the first four are required.
TOPIC_TYPES = {"/state": "sensor_msgs/msg/JointState", "/obstacles": "sensor_msgs/msg/PointCloud2",
               "/nominal_cmd": "std_msgs/msg/Float64MultiArray", "/diagnostics": "diagnostic_msgs/msg/DiagnosticArray",
               "/friction": "std_msgs/msg/Float64", "/nominal_plan": "std_msgs/msg/Float64MultiArray",
               "/nominal_path": "nav_msgs/msg/Path"}
REQUIRED_TOPICS = ("/state", "/obstacles", "/nominal_cmd", "/diagnostics")
MAX_REALIGN = 48      # neighbouring input combinations tried for a command that differs (see compare)


@dataclass
class Difference:
    """One recorded command the replay does not reproduce (index among the node's ok answers)."""
    index: int
    time_s: float          # log time, seconds after the bag's first replayed message
    nominal: list
    recorded_cmd: list
    replayed_cmd: list
    abs_du: float
    recorded_policy: Optional[str]
    replayed_policy: str
    replayed_status: int

    def line(self) -> str:
        fmt = lambda v: "[" + ", ".join(f"{a:.6g}" for a in v) + "]"   # noqa: E731
        policy = ("" if self.recorded_policy in (None, self.replayed_policy)
                  else f", policy {self.recorded_policy} -> {self.replayed_policy}")
        return (f"command {self.index} (t={self.time_s:.3f} s): recorded {fmt(self.recorded_cmd)}, "
                f"replayed {fmt(self.replayed_cmd)}, |du| {self.abs_du:.3g}{policy}"
                + (f", replayed status {self.replayed_status}" if self.replayed_status else ""))


@dataclass
class Report:
    """A replay compared with the node's answers recorded in the bag.

    compared: recorded ok answers whose nominal the replay could compute; matched: of those, the ones with
    |du| <= tolerance (per input) and the same selected policy; unmatched_nominal: recorded answers to a
    nominal the replay had no inputs for; inputs_not_recorded: recorded answers the node made from a state
    or obstacle message (named by its header stamp) that the bag does not hold; missing_outputs: recorded nominals (after the node's first
    answer) that the node never answered, less those it reported passing over (``nominal_dropped_now``,
    its overload policy; counted in dropped_by_node); policy_mismatches: compared answers with another selected policy;
    differences: the compared commands that differ (|du| > tolerance, another policy, or a replayed fallback);
    realigned: identical ones the replay reproduced with an earlier or later state (see compare).
    """
    bag: str
    parameters: str
    tolerance: float
    max_policy_mismatches: int = 0
    max_missing: int = 0
    compared: int = 0
    matched: int = 0
    unmatched_nominal: int = 0
    inputs_not_recorded: int = 0    # ok answers made from a state or cloud (named by stamp) the bag lacks
    missing_outputs: int = 0
    dropped_by_node: int = 0        # nominals the node reported passing over (nominal_dropped_now)
    policy_mismatches: int = 0
    realigned: int = 0
    max_abs_error: float = 0.0
    differences: list = field(default_factory=list)
    selected: list = field(default_factory=list)     # the replayed selected policy of each compared command

    @property
    def passed(self) -> bool:
        return (self.compared > 0 and self.max_abs_error <= self.tolerance
                and self.policy_mismatches <= self.max_policy_mismatches
                and self.missing_outputs <= self.max_missing)

    def as_dict(self) -> dict:
        d = {k: v for k, v in asdict(self).items() if k != "differences"}
        d["match_fraction"] = self.matched / self.compared if self.compared else 0.0
        d["passed"] = self.passed
        d["differences"] = [asdict(x) for x in self.differences]
        return d

    def summary(self, limit: int = 10) -> str:
        """A readable diff: the totals, then the first ``limit`` commands that differ."""
        head = (f"{'PASS' if self.passed else 'FAIL'}: {self.compared} commands compared, {self.matched} identical "
                f"(|du| <= {self.tolerance:g}), max |du| {self.max_abs_error:.3g}, {self.policy_mismatches} "
                f"selected-policy mismatches, {self.missing_outputs} missing outputs, {self.unmatched_nominal} "
                f"without a replayable nominal, {self.inputs_not_recorded} made from inputs the bag lacks, "
                f"{self.realigned} realigned; parameters {self.parameters}")
        lines = [head] + ["  " + d.line() for d in self.differences[:limit]]
        if len(self.differences) > limit:
            lines.append(f"  ... and {len(self.differences) - limit} more")
        return "\n".join(lines)


def _filter_for(bag_path, params_path, overrides=None):
    """(filter, where its parameters came from). ``overrides``: {key: value} over those parameters."""
    from ..config import NODE_ONLY_KEYS, build_filter, load_filter, load_yaml, node_parameters, resolve_path
    from ..ros.bag import read_metadata

    meta = read_metadata(bag_path).get(RUN_METADATA)
    extra = f", with {json.dumps(overrides, sort_keys=True)}" if overrides else ""
    if params_path is None:
        if meta is None or "filter_parameters" not in meta:
            raise ReplayError(f"{bag_path} records no filter parameters (not written by plcbf-launch or "
                              "plcbf-record, by an older one, or with --no-params): give them with --params FILE")
        try:
            params = json.loads(meta["filter_parameters"])
        except ValueError as exc:
            raise ReplayError(f"{bag_path}: the recorded filter parameters are not JSON ({exc})") from None
        params.update(overrides or {})
        return build_filter(params, extra_keys=NODE_ONLY_KEYS), recorded_source(meta) + extra
    path = resolve_path(str(params_path), key="--params")
    model = node_parameters(load_yaml(path, key=str(path)), "safety_filter", str(path)).get("model")
    if meta is not None and meta.get("model") and model != meta["model"]:
        raise ReplayError(f"--params {params_path} is for model '{model}', but the bag was recorded with model "
                          f"'{meta['model']}' (scenario {meta.get('scenario')}, {meta.get('params_file')}); "
                          "leave --params out to use the recorded parameters")
    return load_filter(path, overrides=overrides), str(path) + extra


def recorded_source(meta: dict) -> str:
    """Where the parameters recorded in a bag (its RUN_METADATA record) came from, in words."""
    if meta.get("source") == "plcbf-record":
        try:
            changed = sorted({c["name"] for c in json.loads(meta.get("changed_during_recording", "[]"))})
        except (ValueError, TypeError, KeyError):
            changed = ["(unreadable list)"]
        later = f"; changed during the recording: {', '.join(changed)}" if changed else ""
        return f"recorded in the bag (read from node {meta.get('node')} by plcbf-record{later})"
    return f"recorded in the bag (scenario {meta.get('scenario')}, {meta.get('params_file')})"


def check_topics(bag_path) -> None:
    """ReplayError naming the first required topic the bag lacks, or a topic of another message type."""
    from ..ros.bag import topic_types

    types = topic_types(bag_path)
    for topic, expected in TOPIC_TYPES.items():
        if topic not in types:
            if topic in REQUIRED_TOPICS:
                raise ReplayError(f"{bag_path} has no {topic} topic ({expected}), which the replay needs; "
                                  f"its topics: {', '.join(sorted(types)) or 'none'}")
        elif types[topic] != expected:
            raise ReplayError(f"{bag_path}: topic {topic} is {types[topic] or 'schemaless'}, expected {expected}")


def replay(bag_path, params_path=None, tol: float = 1e-9) -> dict:
    """``params_path`` None: the parameters recorded in the bag. The report of :func:`compare` as a dict."""
    return compare(bag_path, params_path, tol=tol).as_dict()


def compare(bag_path, params_path=None, tol: float = 1e-9, overrides=None, max_policy_mismatches: int = 0,
            max_missing: int = 0) -> Report:
    """Replay ``bag_path`` through the core filter and compare with the node's recorded answers.

    Each nominal is replayed with the inputs the recorder held when it arrived. The recorder and the node
    receive independently, so the node may have used an earlier or a later state, obstacle set or friction
    (a node that fell behind answers queued nominals with newer ones): a command that differs is replayed
    again with the neighbouring inputs (see _neighbours), and counts as identical (``realigned``) if one of
    them reproduces it.
    """
    from ..core.snapshot import make_snapshot
    from ..ros import conversions as conv
    from ..ros.bag import read_bag

    check_topics(bag_path)
    filt, source = _filter_for(bag_path, params_path, overrides)
    names = list(filt.policy_names)
    x = obstacles = plan = path = None
    mu = 1.0
    seq = {"/state": [], "/obstacles": [], "/friction": []}    # every recorded value of these, in order
    times = {topic: [] for topic in seq}                        # and their log times
    by_stamp = {"/state": {}, "/obstacles": {}}    # header stamp (s) -> index in seq (the last with it)
    inputs = {}           # nominal (exact floats) -> [(log time, latest index in seq per topic, plan, path)]
    nominals = []         # every recorded nominal, in order
    recorded = []         # (log time, nominal, cmd, selected policy) of the node's ok answers
    answered = set()      # nominals the node answered (any status)
    node_dropped = 0      # nominals the node reported overtaken by a newer one (nominal_dropped_now)
    t0 = None
    for topic, _type, t, msg in read_bag(bag_path, topics=list(TOPIC_TYPES)):
        t0 = t if t0 is None else t0
        try:
            x, obstacles, mu, plan, path = _take(topic, msg, filt, conv, (x, obstacles, mu, plan, path))
        except conv.MessageError as exc:
            raise ReplayError(f"the bag's {topic} does not fit the filter's model '{filt.spec.model.name}' "
                              f"(parameters {source}): {exc}") from None
        if topic in seq:
            seq[topic].append({"/state": x, "/obstacles": obstacles, "/friction": mu}[topic])
            times[topic].append(t)
            if topic in by_stamp:
                by_stamp[topic][msg.header.stamp.sec + 1e-9 * msg.header.stamp.nanosec] = len(seq[topic]) - 1
        elif topic == "/nominal_cmd":
            key = tuple(float(v) for v in conv.command_from_msg(msg, filt.m))
            nominals.append(key)
            if x is not None and obstacles is not None:
                latest = tuple(len(seq[k]) - 1 for k in seq)        # -1: friction never sent (mu 1)
                inputs.setdefault(key, []).append((t, latest, plan, path))
        elif topic == "/diagnostics":
            for st in msg.status:
                vals = given({kv.key: kv.value for kv in st.values})
                if "nominal" not in vals or "cmd" not in vals:
                    continue
                key = tuple(float(v) for v in vals["nominal"].split(","))
                answered.add(key)
                node_dropped += int(float(vals.get("nominal_dropped_now", 0) or 0))   # overtaken (overload policy)
                if vals.get("status_code") == "0" and vals.get("mode", "filter") == "filter":
                    used = (_stamp(vals.get("state_stamp")), _stamp(vals.get("obstacles_stamp")))
                    recorded.append((t, key, np.array([float(v) for v in vals["cmd"].split(",")]),
                                     vals.get("selected_policy"), used))

    def step(u_nom, ks, plan, path):
        xk, obstacles = seq["/state"][ks[0]], seq["/obstacles"][ks[1]]
        mu = seq["/friction"][ks[2]] if ks[2] >= 0 else 1.0
        snap = make_snapshot(obstacles, mu, filt.spec.max_obstacles,
                             reference_position=xk[list(filt.spec.model.position_indices)])
        u, info = filt.step(xk, snap, np.array(u_nom), plan, path)
        return np.asarray(u, float), names[int(info.selected)], int(info.status)

    def fits(u_node, policy, rep):
        return float(np.max(np.abs(u_node - rep[0]))) <= tol and policy in (None, rep[1]) and rep[2] == 0

    report = Report(bag=str(bag_path), parameters=source, tolerance=tol,
                    max_policy_mismatches=max_policy_mismatches, max_missing=max_missing)
    # The node's OK commands (fallbacks depend on its input timing, not on the filter), each against the
    # newest arrival of its nominal value recorded before the answer (a value can recur), else the first.
    for i, (t, u_nom, u_node, policy, used) in enumerate(recorded):
        arrivals = inputs.get(u_nom, [])
        if not arrivals:
            report.unmatched_nominal += 1
            continue
        before = [inp for inp in arrivals if inp[0] <= t]     # a busy recorder can log the answer first
        _, latest, plan, path = before[-1] if before else arrivals[0]
        # The node names the state and obstacle messages it used by their header stamps: take those. One the
        # bag never got (the recorder stopped first, at the end of a run) leaves nothing to replay it with.
        if any(stamp is not None and stamp not in by_stamp[topic] for topic, stamp in zip(("/state", "/obstacles"), used)):
            report.inputs_not_recorded += 1
            continue
        latest = list(latest)
        for j, (topic, stamp) in enumerate(zip(("/state", "/obstacles"), used)):
            latest[j] = by_stamp[topic].get(stamp, latest[j])
        latest = tuple(latest)
        rep = step(u_nom, latest, plan, path)
        if not fits(u_node, policy, rep):
            other = next((r for r in (step(u_nom, ks, plan, path) for ks in _neighbours(latest, seq, times, t))
                          if fits(u_node, policy, r)), None)
            if other is not None:
                rep = other
                report.realigned += 1
        u_rep, policy_rep, status_rep = rep
        du = float(np.max(np.abs(u_node - u_rep)))
        report.compared += 1
        report.selected.append(policy_rep)
        report.matched += fits(u_node, policy, rep)
        report.max_abs_error = max(report.max_abs_error, du)
        report.policy_mismatches += policy is not None and policy != policy_rep
        if not fits(u_node, policy, rep):
            report.differences.append(Difference(i, (t - t0) * 1e-9, list(u_nom), u_node.tolist(), u_rep.tolist(), du,
                                                 policy, policy_rep, status_rep))
    seen = [k for k, n in enumerate(nominals) if n in answered]     # start-up and shut-down are not missing
    unanswered = sum(n not in answered for n in nominals[seen[0]:seen[-1]]) if seen else 0
    report.dropped_by_node = node_dropped
    report.missing_outputs = max(0, unanswered - node_dropped)    # the node's own drops are not missing
    return report


def _stamp(value):
    """A header stamp reported in /diagnostics ('n/a', absent or unparsable: None)."""
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def _neighbours(latest, seq, times, t_answer):
    """Other inputs the node may have used for a nominal the recorder saw with ``latest`` (an index per
    topic of ``seq``): per topic the two values before and every later one recorded up to the answer (and
    one more), combined, the nearest first, at most MAX_REALIGN of them (a bag replayed with other parameters
    tries them for every command that differs)."""
    ranges = []
    for (topic, values), k in zip(seq.items(), latest):
        if k < 0:
            ranges.append([k])
            continue
        newest = min(len(values) - 1, bisect.bisect_right(times[topic], t_answer))
        ranges.append(sorted(range(max(0, k - 2), max(k, newest) + 1), key=lambda j, k=k: abs(j - k)))
    combos = sorted(itertools.product(*ranges), key=lambda ks: sum(abs(a - b) for a, b in zip(ks, latest)))
    return [ks for ks in combos if ks != tuple(latest)][:MAX_REALIGN]


def _take(topic, msg, filt, conv, latest):
    """The latest (state, obstacles, friction, plan, path) after message ``msg`` of ``topic``."""
    x, obstacles, mu, plan, path = latest
    if topic == "/state":
        x = conv.state_from_joint_state(msg, filt.spec.model.state_names)
    elif topic == "/obstacles":
        obstacles = conv.obstacles_from_cloud(msg)
    elif topic == "/friction":
        mu = float(msg.data)
    elif topic == "/nominal_plan":
        plan = conv.plan_from_msg(msg, filt.m)
    elif topic == "/nominal_path":
        path = conv.path_from_msg(msg, len(filt.spec.model.position_indices))
    elif topic == "/nominal_cmd":
        conv.command_from_msg(msg, filt.m)          # a size mismatch is reported here
    return x, obstacles, mu, plan, path
