"""A frozen filter over ROS: the safety_filter process SIGSTOPped for STALL_S wall seconds in the middle of a
closed loop (plcbf-launch's run(), its ``on_tick`` hook sends SIGSTOP once the filter has answered
STOP_AFTER_CMDS commands and SIGCONT STALL_S later), for the highway and the warehouse quadrotor.

The run must end without a collision and without a loss of control (the quadrotor's roll and pitch stay
well below pi/2, the car stays on the road), the summary must name the stall (its episode time and a length of
about STALL_S) and count the deadline misses, and the robot's command timeout (the simulator's
cmd_timeout, then its safe action) must have taken over during the freeze.
Sizes: the highway at rate factor 1 for 8 simulated s; the quadrotor with an 8-heading library (eight headings
+ the waypoint nominal, the library of test_quadrotor_launch.py: its JIT warm-up stays short, and whichever of the
two runs second reads the compiled step back from the compilation cache) for 6 simulated s. Episodes are bounded by counts; the deadlines only bound a hang.
"""
import json
import os
import signal
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
STALL_S = 1.5
STOP_AFTER_CMDS = 40       # 2 s of commands at 20 Hz: the loop is running and the filter has settled
CASES = {"highway": 8.0, "quadrotor": 6.0}     # simulated seconds


def _params(case: str, tmp: Path, filter_params=None) -> str:
    text = (REPO / "config" / f"{case}.yaml").read_text()
    for k, v in (filter_params or {}).items():           # appended to the ros__parameters block
        text = text.rstrip("\n") + f"\n    {k}: {v}\n"
    if case == "quadrotor":      # the small library of test_quadrotor_launch.py: the compiled step is shared
        assert "library_count: 0" in text and "library_file: quadrotor_recommended_library.yaml" in text
        text = text.replace("library_count: 0", "library_count: 8").replace(
            "library_file: quadrotor_recommended_library.yaml", "library_file: quadrotor_library.yaml")
    path = tmp / f"{case}.yaml"
    path.write_text(text)
    return str(path)


def stalled_run(case: str, tmp: Path, domain_id: int, filter_params=None, sim_params=None):
    """run() with the filter frozen for STALL_S; returns (summary, out, what the hook saw)."""
    from plcbf_ros.launch.cli import run

    out = tmp / "run"
    seen = {}

    def on_tick(procs, received, sim_time_s):
        pid = procs["safety_filter"][0].pid
        if "stopped" not in seen and received.get("/cmd", 0) >= STOP_AFTER_CMDS:
            os.kill(pid, signal.SIGSTOP)
            seen.update(stopped=time.monotonic(), sim_time_s=sim_time_s, pid=pid)
        elif "stopped" in seen and "continued" not in seen and time.monotonic() - seen["stopped"] >= STALL_S:
            os.kill(pid, signal.SIGCONT)
            seen.update(continued=time.monotonic())

    try:
        with pytest.MonkeyPatch.context() as mp:       # run() exports the domain to this process: restore it
            mp.setenv("ROS_DOMAIN_ID", str(domain_id))
            mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
            summary = run(case, out, CASES[case], params_file=_params(case, tmp, filter_params), rate_factor=1.0,
                          domain_id=domain_id, quiet=True, on_tick=on_tick, sim_params=sim_params)
    finally:
        if "stopped" in seen and "continued" not in seen:     # never leave a stopped process behind
            os.kill(seen["pid"], signal.SIGCONT)
    return summary, out, seen


def _report(summary, out: Path) -> str:
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(out.glob("*.log")))
    return f"{json.dumps(summary, indent=1)[:5000]}\n{logs}"


def _states(out: Path) -> np.ndarray:
    from plcbf_ros.ros.bag import read_bag

    return np.array([list(msg.position) for topic, _, _, msg in read_bag(out / "run.mcap") if topic == "/state"])


@pytest.fixture(scope="module", params=sorted(CASES))
def stalled(request, tmp_path_factory, launch_domain_id):
    summary, out, seen = stalled_run(request.param, tmp_path_factory.mktemp(f"stall_{request.param}"),
                                     launch_domain_id)
    return {"case": request.param, "summary": summary, "out": out, "seen": seen, "report": _report(summary, out)}


def test_the_run_ends_safe_through_the_stall(stalled):
    s, seen = stalled["summary"], stalled["seen"]
    assert "continued" in seen, stalled["report"]             # the freeze happened mid-episode
    assert s["failure"] is None and not s["interrupted"], stalled["report"]
    assert s["collided"] is False and s["min_clearance_m"] > 0, stalled["report"]
    assert s["steps"] >= round(CASES[stalled["case"]] / 0.05) - 1, stalled["report"]    # ran to its end
    x = _states(stalled["out"])
    if stalled["case"] == "quadrotor":       # no loss of control: never near inverted, bounded speed and rates
        # (the simulator's brake-to-hover law alone tilts it up to ~0.9 rad from 5-8 m/s; a tumble, as with a
        # torque command held open loop, goes past pi/2 within a second)
        assert np.max(np.abs(x[:, 6:8])) < 1.2 and np.max(np.linalg.norm(x[:, 3:6], axis=1)) < 12.0 \
            and np.max(np.abs(x[:, 9:12])) < 4.0, (np.max(np.abs(x[:, 6:8])), stalled["report"])
    else:                                    # the car keeps its heading within the road's sense
        assert np.max(np.abs(x[:, 2])) < 0.6, stalled["report"]


def test_the_summary_names_the_stall(stalled):
    from plcbf_ros.launch.report import summary_lines

    s, seen = stalled["summary"], stalled["seen"]
    assert len(s["stalls"]) == 1, stalled["report"]
    stall = s["stalls"][0]
    assert STALL_S - 0.1 <= stall["length_s"] <= STALL_S + 0.6, stalled["report"]
    # episode time of the command that ended it, less its wall length: the simulator lags the wall clock a
    # little under load, so the start reads up to a few steps late
    assert abs(stall["t_s"] - seen["sim_time_s"]) <= 0.5, (stall, seen)
    assert s["longest_cmd_gap_ms"] >= 1e3 * (STALL_S - 0.1)
    # the periods of the freeze passed without a command, and the nominals the filter got late are misses
    assert s["periods_without_cmd"] >= STALL_S / s["control_period_s"] - 3, stalled["report"]
    assert s["deadline_misses"] >= 5, stalled["report"]
    text = "\n".join(summary_lines(s))
    assert f"STALL: no command for {stall['length_s']:.2f} s" in text, text
    # the robot's command timeout took over during the freeze (cmd_timeout 0.5 s < STALL_S)
    assert s["cmd_timeouts"] >= 1 and s["brake_steps_without_cmd"] >= 10, stalled["report"]
    assert (stalled["out"] / "run.png").is_file()
