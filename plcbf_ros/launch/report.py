"""What plcbf-launch prints: the progress line while it runs and the summary at the end.

The same words as the node's /diagnostics: ``selected_policy`` (the certified backup whose constraint
the QP used, or the fallback's policy) and ``intervening`` (whether the command differs from the
nominal). Status codes are printed with their names (plcbf_ros/core/status.py). Also the command
accounting: which nominal commands got no answer and no reported drop (``command_accounting``).
"""
from __future__ import annotations

import collections
import sys

from ..core.status import Status


def status_name(code) -> str:
    try:
        return Status(int(code)).reason
    except ValueError:
        return "unknown"


def status_counts(diags) -> dict:
    """{'<code> <name>': number of command diagnostics with that status}, codes in order."""
    counts = collections.Counter(int(d["status_code"]) for d in diags if "status_code" in d and "cmd" in d)
    return {f"{c} {status_name(c)}": n for c, n in sorted(counts.items())}


def _count(value) -> int:
    """A /diagnostics counter (text); 0 where it is absent or not a number."""
    try:
        return int(value)
    except (TypeError, ValueError):
        return 0


def command_accounting(nominals: int, cmds: int, startup_unanswered: int, diags) -> dict:
    """How the nominal commands were served, from the recorder's counts and the command diagnostics.

    ``nominals_dropped``: the filter's last cumulative ``nominal_dropped`` (nominals it skipped because a
    newer one was queued). ``timer_commands``: cmds the status timer published (a fallback, no answer):
    the command diagnostics without ``nominal_dropped_now``, which every answer carries; 0 for a filter
    that reports no such key. ``missed_commands``: nominals that got neither an answer nor a reported
    drop, ``nominals - startup_unanswered - (cmds - timer_commands) - dropped``, never below 0.

    ``startup_unanswered`` (the recorder's count: nominals pending at the first cmd, minus the one it
    answers) already holds the nominals the filter dropped at its first answer (that answer's
    ``nominal_dropped_now``), so those (at most ``startup_unanswered`` of them) are not subtracted twice.
    Diagnostics without the keys (an older filter) count as no drops.
    """
    with_total = [d for d in diags if "nominal_dropped" in d]
    dropped = _count(with_total[-1]["nominal_dropped"]) if with_total else 0
    commands = [d for d in diags if "cmd" in d]
    answers = [d for d in commands if "nominal_dropped_now" in d]
    timer = len(commands) - len(answers) if answers else 0
    at_first = _count(answers[0]["nominal_dropped_now"]) if answers else 0
    counted_at_startup = min(at_first, max(0, int(startup_unanswered)))
    answered = int(cmds) - timer
    missed = int(nominals) - int(startup_unanswered) - answered - (dropped - counted_at_startup)
    return {"nominals_dropped": dropped, "timer_commands": timer, "missed_commands": max(0, missed)}


def _float(value):
    try:
        return float(value)
    except (TypeError, ValueError):
        return None


def deadline_summary(diags) -> dict:
    """Deadlines from the filter's command diagnostics (runtime.DeadlineMonitor's values): the control
    period, the deadline misses and the periods without a command (its last cumulative counts), the longest
    gap between commands, the filter
    step p99 it reports, and each stall as an event ``{"t_s", "length_s"}`` in simulated time (the
    launcher's ``_t`` of the command that ended it, less its length). ``deadline_miss_times_s``: when each
    late answer went out (at most 200, for run.png). None where the filter reports no such key."""
    commands = [d for d in diags if "cmd" in d]
    total = [d for d in diags if "deadline_misses" in d]
    stalls = []
    for d in commands:
        length, t = _float(d.get("stall_s")), _float(d.get("_t"))
        if length is not None:
            stalls.append({"t_s": None if t is None else round(max(0.0, t - length), 3), "length_s": round(length, 3)})
    gaps = [g for g in (_float(d.get("longest_cmd_gap_ms")) for d in total) if g is not None]
    late = [_float(d.get("_t")) for d in commands if d.get("deadline_met") == "False"]
    return {"control_period_s": _float(commands[-1].get("control_period_s")) if commands else None,
            "deadline_misses": _count(total[-1]["deadline_misses"]) if total else None,
            "periods_without_cmd": _count(total[-1].get("periods_without_cmd")) if total else None,
            "longest_cmd_gap_ms": max(gaps) if gaps else None,
            "step_ms_p99_filter": _float(total[-1].get("step_ms_p99")) if total else None,
            "stalls": stalls,
            "deadline_miss_times_s": [t for t in late if t is not None][:200]}


def join_lines(domain_id: int) -> list:
    """How to see the launcher's topics from another terminal: its children talk on their own DDS domain,
    on this host only (launch/cli.py isolated_env), which a shell must name to join."""
    env = f"ROS_DOMAIN_ID={int(domain_id)} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST"
    return [f"  ROS domain: {int(domain_id)}, this host only (--domain-id N picks another); to join from another shell:",
            f"    {env} ros2 topic echo /cmd",
            f"    {env} plcbf-record -o my_run.mcap --all"]


def progress_line(scenario: str, wall_s: float, states: int, cmds: int, last_diag: dict | None) -> str:
    if cmds == 0:
        return (f"  [{scenario}] {wall_s:5.1f} s wall | state msgs {states:5d} | waiting for the first command "
                f"(nominal_planner starting: imports and its JIT compile)")
    d = last_diag or {}
    return (f"  [{scenario}] {wall_s:5.1f} s wall | state msgs {states:5d} | cmd {cmds:5d}"
            f" | selected_policy {d.get('selected_policy', '-'):<12s} | intervening {d.get('intervening', '-')}")


class Progress:
    """One progress line rewritten in place on a terminal; one line per update in a log or pipe."""

    def __init__(self, stream=None):
        self.stream = stream or sys.stdout
        self.tty = bool(getattr(self.stream, "isatty", lambda: False)())
        self.open = False

    def show(self, line: str) -> None:
        if self.tty:
            self.stream.write("\r" + line)
            self.open = True
        else:
            self.stream.write(line + "\n")
        self.stream.flush()

    def end(self) -> None:
        if self.open:
            self.stream.write("\n")
            self.stream.flush()
            self.open = False


def _ms(v) -> str:
    return "n/a" if v is None else f"{v:.3f}"


def failure_line(s: dict):
    """'FAILED: <what> (episode time, commands answered)' for a run that failed, else None."""
    f = s.get("failure")
    if not f:
        return None
    t = f.get("episode_time_s")
    when = "" if t is None else f" (episode time {t:.2f} s, {f.get('commands_answered', '?')} commands answered)"
    return f"  FAILED: {f['message']}{when}"


def summary_lines(s: dict) -> list:
    """The closing lines of plcbf-launch: the failure or interruption if any, then only what applies to
    the scenario (goal_reached only where the scenario has a goal), status codes with their names."""
    lines = [line for line in (failure_line(s),) if line]
    if s.get("interrupted"):
        lines.append(f"  interrupted by {s.get('interrupted_by') or 'SIGINT'}: children stopped, bag closed")
    collided = "unknown (no simulator summary)" if s.get("collided", False) is None else s["collided"]
    first = f"  collided={collided}"
    if s.get("goal_reached") is not None:
        first += f" goal_reached={s['goal_reached']}"
        if s.get("goal_tolerance_m") is not None:
            first += f" (within {s['goal_tolerance_m']:g} m)"
    clearance = s.get("min_clearance_m")
    first += (f" steps={s['steps']} min_clearance={'n/a' if clearance is None else f'{clearance:.3f}'} m"
              f" intervening={s['interventions']}/{s.get('commands', '?')} commands")
    lines += [first,
              f"  filter p50/p99 {_ms(s['filter_ms_p50'])}/{_ms(s['filter_ms_p99'])} ms, e2e p99 "
              f"{_ms(s['e2e_ms_p99'])} ms, missed={s['missed_commands']} dropped={s.get('nominals_dropped', 0)}"]
    if s.get("deadline_misses") is not None:
        period = s.get("control_period_s")
        gap = s.get("longest_cmd_gap_ms")
        lines.append(f"  deadlines: period {'n/a' if period is None else f'{period * 1e3:.0f}'} ms, "
                     f"missed {s['deadline_misses']}, periods without a command "
                     f"{s.get('periods_without_cmd', 'n/a')}, longest gap between commands "
                     f"{'n/a' if gap is None else f'{gap:.0f}'} ms, stalls {len(s.get('stalls') or [])}"
                     + (f", robot command timeouts {s['cmd_timeouts']}" if s.get("cmd_timeouts") else ""))
    for st in s.get("stalls") or []:
        when = "?" if st.get("t_s") is None else f"{st['t_s']:.2f}"
        lines.append(f"  STALL: no command for {st['length_s']:.2f} s from episode time {when} s")
    counts = s.get("status_counts") or {}
    if counts:
        lines.append("  status: " + ", ".join(f"{k} x{n}" for k, n in counts.items()))
    return lines
