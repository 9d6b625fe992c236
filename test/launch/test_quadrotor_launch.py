"""The warehouse quadrotor over ROS: simulator, waypoint nominal planner (nominal_cmd + nominal_path)
and safety filter as separate processes, through the launcher's run().

One short episode per module: 4 simulated seconds at rate factor 2 with a small library
(library_count 8: eight headings + the waypoint nominal, so the JIT warm-up stays short), on its
own localhost-only DDS domain. The tests then read the bag back.
"""
import math
from collections import Counter
from pathlib import Path

import numpy as np
import pytest


REPO = Path(__file__).resolve().parents[2]
SIM_SECONDS = 4.0
U_MAX = 10.0


@pytest.fixture(scope="module")
def launched(tmp_path_factory, quadrotor_launch_domain_id):
    from plcbf_ros.launch.cli import run

    tmp = tmp_path_factory.mktemp("quadrotor_launch")
    params = tmp / "quadrotor_small.yaml"
    text = (REPO / "config" / "quadrotor.yaml").read_text()
    assert "library_count: 0" in text and "library_file: quadrotor_recommended_library.yaml" in text
    params.write_text(text.replace("library_count: 0", "library_count: 8")
                      .replace("library_file: quadrotor_recommended_library.yaml", "library_file: quadrotor_library.yaml"))
    out = tmp / "run"
    with pytest.MonkeyPatch.context() as mp:       # run() exports the domain to this process: restore it
        mp.setenv("ROS_DOMAIN_ID", str(quadrotor_launch_domain_id))
        mp.setenv("ROS_AUTOMATIC_DISCOVERY_RANGE", "LOCALHOST")
        summary = run("quadrotor", out, SIM_SECONDS, params_file=str(params), rate_factor=2.0,
                      domain_id=quadrotor_launch_domain_id, quiet=True)
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-2000:]}" for p in sorted(out.glob("*.log")))
    return {"summary": summary, "out": out, "params": params, "report": f"{summary}\n{logs}"}


@pytest.fixture(scope="module")
def bag_messages(launched):
    from plcbf_ros.ros.bag import read_bag

    bag = launched["out"] / "run.mcap"
    assert bag.is_file(), launched["report"]
    return list(read_bag(bag))


def test_episode_summary(launched):
    s = launched["summary"]
    assert s["error"] is None and s["interrupted"] is False, launched["report"]
    assert s["scenario"] == "quadrotor"
    assert s["collided"] is False
    assert s["steps"] == round(SIM_SECONDS / 0.05)
    assert s["missed_commands"] == 0
    assert s["recorder_errors"] == []
    assert all(c == 0 for c in s["exit_codes"].values()), s["exit_codes"]
    assert "plot" in s and (launched["out"] / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n", s.get("plot_error")


def test_bag_has_path_and_commands(launched, bag_messages):
    counts = Counter(topic for topic, _, _, _ in bag_messages)
    written = launched["summary"]["messages_written"]
    for topic in ("/state", "/obstacles", "/nominal_cmd", "/nominal_path", "/cmd", "/diagnostics"):
        assert counts[topic] > 0 and counts[topic] == written[topic], topic
    types = {topic: type_name for topic, type_name, _, _ in bag_messages}
    assert types["/nominal_path"] == "nav_msgs/msg/Path"
    # the planner sends its path with (before) every command; the recorder's two subscriptions match the
    # planner separately, so on a loaded machine the first path or two can precede the match (seen once in CI:
    # 142 paths for 143 commands)
    assert 0 <= counts["/nominal_cmd"] - counts["/nominal_path"] <= 2, counts


def test_recorded_path_is_the_planners(bag_messages):
    from plcbf_ros.ros import conversions as conv
    from plcbf_ros.scenarios.quadrotor import WAYPOINTS

    paths = [conv.path_from_msg(msg, 2) for topic, _, _, msg in bag_messages if topic == "/nominal_path"]
    w = np.asarray(WAYPOINTS)
    for p in paths:
        assert 2 <= len(p) <= len(w)
        np.testing.assert_array_equal(p, w[: len(p)])       # visited waypoints, current target last
    frames = {msg.header.frame_id for topic, _, _, msg in bag_messages if topic == "/nominal_path"}
    assert frames == {"map"}


def test_commands_finite_and_in_the_box(bag_messages):
    cmds = [list(msg.data) for topic, _, _, msg in bag_messages if topic == "/cmd"]
    assert cmds
    for u in cmds:
        assert len(u) == 4
        assert all(math.isfinite(v) and -U_MAX <= v <= U_MAX for v in u), u


def test_filter_used_the_path(bag_messages):
    from plcbf_ros.runtime import given      # every message carries every key; 'n/a' where it has no value

    diags = [given({kv.key: kv.value for kv in st.values}) for topic, _, _, msg in bag_messages
             if topic == "/diagnostics" for st in msg.status]
    stepped = [d for d in diags if "path_points" in d]
    assert stepped
    # every command answered while the planner ran had its path (at least start and target)
    with_path = [d for d in stepped if d["status_code"] == "0"]
    assert with_path and all(int(d["path_points"]) >= 2 for d in with_path)
    assert {d["selected_policy"] for d in stepped} <= {f"heading_{i}" for i in range(8)} | {"nominal"}


def test_obstacles_beyond_max_obstacles_are_counted(launched, bag_messages):
    """obstacles_dropped (per command) and the summary's maximum against the clouds in the bag: the node
    keeps the nearest max_obstacles (28: 16 pillars + 12 sensed), so a cloud of n drops max(0, n - 28)."""
    max_obstacles = 28
    assert f"max_obstacles: {max_obstacles}" in launched["params"].read_text()
    sizes = [msg.width * msg.height for topic, _, _, msg in bag_messages if topic == "/obstacles"]
    assert min(sizes) >= 16                                  # the pillars are always in the cloud
    dropped = [int(kv.value) for topic, _, _, msg in bag_messages if topic == "/diagnostics"
               for st in msg.status for kv in st.values if kv.key == "obstacles_dropped" and kv.value != "n/a"]
    assert dropped and max(dropped) <= max(0, max(sizes) - max_obstacles)
    assert launched["summary"]["obstacles_dropped_max"] == max(dropped)


def test_bag_replays_bit_for_bit_with_the_recorded_path(launched):
    """The node's ok commands are reproduced bit for bit (tolerance 0) by the core filter from the recorded
    state, obstacles and nominal path (replay feeds /nominal_path like the node): the path the node used
    is the one in the bag."""
    from plcbf_ros.replay.offline import replay

    res = replay(launched["out"] / "run.mcap", launched["params"], tol=0.0)
    assert res["compared"] >= 50, res
    assert res["matched"] == res["compared"] and res["max_abs_error"] == 0.0 and res["passed"], res
