"""plcbf-launch end to end: simulator, nominal planner and safety filter as separate processes.

One ~10 s episode (8 simulated seconds at rate factor 2 plus start-up), run once per module;
the tests then check its summary, bag and plot.
"""
import json
import math
import os
import subprocess
import sys
from collections import Counter
from pathlib import Path

import numpy as np
import pytest


REPO = Path(__file__).resolve().parents[2]
BAG_TOPICS = ("/state", "/obstacles", "/friction", "/nominal_cmd", "/cmd", "/diagnostics",
              "/safety_filter/selected_policy")


@pytest.fixture(scope="module")
def launched(tmp_path_factory, launch_domain_id):
    out = tmp_path_factory.mktemp("launch") / "run"
    env = dict(os.environ, ROS_DOMAIN_ID=str(launch_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST",
               PYTHONUNBUFFERED="1")
    try:
        proc = subprocess.run([sys.executable, "-m", "plcbf_ros.launch.cli", "double_integrator",
                               "--duration", "8", "--rate-factor", "2", "--out", str(out)],
                              cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    except subprocess.TimeoutExpired as exc:
        pytest.fail(f"plcbf-launch did not finish in 120 s; stdout: {exc.stdout!r}")
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(out.glob("*.log")))
    report = f"exit {proc.returncode}\nstdout:\n{proc.stdout[-3000:]}\nstderr:\n{proc.stderr[-3000:]}\n{logs}"
    summary_path = out / "summary.json"
    summary = json.loads(summary_path.read_text()) if summary_path.exists() else None
    return {"proc": proc, "out": out, "summary": summary, "report": report}


@pytest.fixture(scope="module")
def bag_messages(launched):
    from plcbf_ros.ros.bag import read_bag

    bag = launched["out"] / "run.mcap"
    assert bag.is_file(), launched["report"]
    return list(read_bag(bag))


def test_exit_code_and_summary(launched):
    assert launched["proc"].returncode == 0, launched["report"]
    s = launched["summary"]
    assert s is not None, launched["report"]
    assert s["error"] is None and s["interrupted"] is False
    assert s["collided"] is False
    assert s["interventions"] >= 1
    assert s["steps"] > 100
    assert s["missed_commands"] == 0
    assert s["recorder_errors"] == []
    assert s["bag"] == str(launched["out"] / "run.mcap")


def test_summary_timings_are_the_nodes_own(launched, bag_messages):
    """The summary's filter-step and node-latency figures are those the node reported per command
    (recomputed from the bag's /diagnostics), and each command's node latency contains its filter step."""
    from plcbf_ros.runtime import given      # every message carries every key; 'n/a' where it has no value

    diags = [given({kv.key: kv.value for kv in st.values}) for topic, _, _, msg in bag_messages
             if topic == "/diagnostics" for st in msg.status]
    solve = np.array([float(d["solve_time_ms"]) for d in diags if "solve_time_ms" in d])
    latency = np.array([float(d["node_latency_ms"]) for d in diags if d.get("node_latency_ms", "n/a") != "n/a"])
    both = [(float(d["solve_time_ms"]), float(d["node_latency_ms"])) for d in diags
            if "solve_time_ms" in d and d.get("node_latency_ms", "n/a") != "n/a"]
    assert len(both) > 100
    assert all(lat >= step for step, lat in both), min(lat - step for step, lat in both)
    s = launched["summary"]
    assert s["filter_ms_p50"] == float(np.percentile(solve[1:], 50))
    assert s["node_latency_ms_p50"] == float(np.percentile(latency[1:], 50))


def test_recorder_wrote_everything_it_received(launched):
    s = launched["summary"]
    written, received = s["messages_written"], s["messages_received"]
    for topic in set(written) | set(received):
        assert written.get(topic, 0) == received.get(topic, 0), topic
    for topic in BAG_TOPICS:
        assert written.get(topic, 0) > 0, topic


def test_processes_stopped_cleanly(launched):
    codes = launched["summary"]["exit_codes"]
    assert set(codes) == {"simulator", "nominal_planner", "safety_filter"}
    assert all(c == 0 for c in codes.values()), codes


def test_bag_contents_match_summary(launched, bag_messages):
    counts = Counter(topic for topic, _, _, _ in bag_messages)
    written = launched["summary"]["messages_written"]
    for topic in BAG_TOPICS:
        assert counts[topic] == written[topic], topic
    types = {topic: type_name for topic, type_name, _, _ in bag_messages}
    assert types["/cmd"] == "std_msgs/msg/Float64MultiArray"
    assert types["/diagnostics"] == "diagnostic_msgs/msg/DiagnosticArray"
    log_times = [t for _, _, t, _ in bag_messages]
    assert log_times == sorted(log_times)


def test_bag_cmd_values_finite_and_bounded(bag_messages):
    cmds = [list(msg.data) for topic, _, _, msg in bag_messages if topic == "/cmd"]
    assert cmds
    for u in cmds:
        assert len(u) == 2
        assert all(math.isfinite(v) and -0.5 <= v <= 0.5 for v in u), u


def test_bag_diagnostics_have_selected_policy(bag_messages):
    selected = [kv.value for topic, _, _, msg in bag_messages if topic == "/diagnostics"
                for st in msg.status for kv in st.values if kv.key == "selected_policy" and kv.value != "n/a"]
    assert selected
    names = {msg.data for topic, _, _, msg in bag_messages if topic == "/safety_filter/selected_policy"}
    assert set(selected) <= {"nominal", "stop", "up", "down"}
    assert names <= {"nominal", "stop", "up", "down"} and names


def test_plot_written(launched):
    png = launched["out"] / "run.png"
    assert png.is_file() and png.stat().st_size > 0, launched["summary"].get("plot_error")
    assert png.read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"


def test_bag_replays_through_the_core_filter_bit_for_bit(launched):
    """The recorded ok commands are reproduced bit for bit (tolerance 0) by the core filter from the
    recorded inputs on the machine that recorded them: the filter is a pure float64 function of state,
    obstacles, friction and nominal (docs/replay.md)."""
    from plcbf_ros.replay.offline import replay

    res = replay(launched["out"] / "run.mcap", REPO / "config" / "double_integrator.yaml", tol=0.0)
    assert res["compared"] >= 100, res
    assert res["matched"] == res["compared"] and res["max_abs_error"] == 0.0, res
    assert res["policy_mismatches"] == 0 and res["passed"], res


def test_bag_replays_with_the_parameters_it_records(launched, capsys):
    """`plcbf-replay run.mcap --tol 0 --check` with no --params: the bag records the run's parameters."""
    from plcbf_ros.replay.cli import main

    assert main([str(launched["out"] / "run.mcap"), "--tol", "0", "--check"]) == 0
    out = capsys.readouterr().out
    assert "recorded in the bag (scenario double_integrator" in out
    res = json.loads(out.strip().splitlines()[-1])
    assert res["compared"] >= 100 and res["matched"] == res["compared"] and res["max_abs_error"] == 0.0, res


def test_diagnostics_say_whether_the_command_was_changed(bag_messages):
    diags = [{kv.key: kv.value for kv in st.values} for topic, _, _, msg in bag_messages if topic == "/diagnostics"
             for st in msg.status]
    answered = [d for d in diags if d.get("nominal", "n/a") != "n/a" and d.get("cmd", "n/a") != "n/a"]
    assert answered
    for d in answered:
        changed = max(abs(float(a) - float(b)) for a, b in zip(d["cmd"].split(","), d["nominal"].split(",")))
        assert d["intervening"] == str(changed > 1e-9), d
    assert {d["intervening"] for d in answered} == {"True", "False"}


def test_filter_log_has_no_error_from_the_shutdown(launched):
    """The launcher stops the filter first: no stale-nominal ERROR once the planner is gone."""
    log = (launched["out"] / "safety_filter.log").read_text()
    assert "ready:" in log
    assert "[ERROR]" not in log, log[-2000:]


def test_the_launcher_prints_its_ros_domain_and_how_to_join_it(launched):
    """Its children talk on a private domain: a user beside it must be told which, and how to join."""
    out = launched["proc"].stdout
    domain = launched["summary"]["ros_domain_id"]
    assert 1 <= domain <= 200                                         # launch/cli.py isolated_env
    assert f"ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ros2 topic echo /cmd" in out, out
    assert f"ROS_DOMAIN_ID={domain} ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST plcbf-record -o" in out, out
    assert out.index("ROS domain:") < out.index("| cmd")          # printed at the start, before the episode


def test_the_launcher_never_forks_after_importing_jax(launched):
    assert "os.fork() was called" not in launched["proc"].stderr, launched["report"]
