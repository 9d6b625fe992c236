"""What plcbf-launch prints: the progress line while it runs and the summary at the end.

The same words as the node's /diagnostics: ``selected_policy`` (the certified backup whose constraint
the QP used, or the fallback's policy) and ``intervening`` (whether the command differs from the
nominal). Status codes are printed with their names (plcbf_ros/core/status.py).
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


def summary_lines(s: dict) -> list:
    """The closing lines of plcbf-launch: only what applies to the scenario (goal_reached only where
    the scenario has a goal), status codes with their names."""
    first = f"  collided={s['collided']}"
    if s.get("goal_reached") is not None:
        first += f" goal_reached={s['goal_reached']}"
    clearance = s.get("min_clearance_m")
    first += (f" steps={s['steps']} min_clearance={'n/a' if clearance is None else f'{clearance:.3f}'} m"
              f" intervening={s['interventions']}/{s.get('commands', '?')} commands")
    lines = [first,
             f"  filter p50/p99 {_ms(s['filter_ms_p50'])}/{_ms(s['filter_ms_p99'])} ms, e2e p99 "
             f"{_ms(s['e2e_ms_p99'])} ms, missed={s['missed_commands']}"]
    counts = s.get("status_counts") or {}
    if counts:
        lines.append("  status: " + ", ".join(f"{k} x{n}" for k, n in counts.items()))
    return lines
