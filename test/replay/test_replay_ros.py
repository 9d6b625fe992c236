"""`plcbf-replay --ros`: golden bags played into a spawned safety_filter node over ROS, sim time from /clock.

The node runs the same float64 filter as the recording, so its answers must equal the recorded ones
within the offline replay's tolerance (1e-9 per input; measured: max |du| 1.35e-13 double integrator,
1.2e-10 highway, 5.2e-12 quadrotor, the same as the offline replay of the current code gives), with
the same selected policies and no nominal left unanswered. Each nominal waits for its answer
(lockstep, the default), so a stall of this shared machine delays the replay but changes nothing the
node sees (its clock is the bag's). All three bags run in CI: the double integrator ~17 s, the node's
start-up included, the highway 22-30 s, the quadrotor 25-65 s (it compiles slowly); none is ever skipped
(a quick local run selects one: ``-k double_integrator``).
"""
import json
import re
from pathlib import Path

import numpy as np
import pytest

import rclpy  # noqa: E402,F401  (a missing rclpy fails the session: test/required_packages.py)

from plcbf_ros.replay import cli as replay_cli  # noqa: E402
from plcbf_ros.replay import offline as rp  # noqa: E402
from plcbf_ros.replay import over_ros as rr  # noqa: E402
from plcbf_ros.ros.bag import copy_bag, read_bag, topic_counts  # noqa: E402
from plcbf_ros.testing import replay_bag_ros  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "test" / "data"
TOL = 1e-9


def _recorded(bag):
    """(the node's /safety_filter/selected_policy messages, its ok answers in /diagnostics as dicts)."""
    selected, answers = [], []
    for topic, _, _, msg in read_bag(bag, topics=["/safety_filter/selected_policy", "/diagnostics"]):
        if topic == "/diagnostics":
            answers += [{kv.key: kv.value for kv in st.values} for st in msg.status]
        else:
            selected.append(msg.data)
    return selected, [a for a in answers if a.get("cmd", "n/a") != "n/a" and a.get("status_code") == "0"]


@pytest.mark.parametrize("scenario", ["double_integrator", "highway", "quadrotor"])
def test_golden_bag_replays_over_ros(scenario, launch_domain_id):
    bag = DATA / f"{scenario}.mcap"
    report = replay_bag_ros(bag, tol=TOL, domain_id=launch_domain_id)
    selected, answers = _recorded(bag)
    assert report.passed, report.summary()
    # every recorded ok answer was compared with the live node's answer to the same nominal
    assert report.compared == len(answers) >= 50 and report.unmatched_nominal == 0, report.summary()
    assert report.max_abs_error <= TOL and report.differences == [] and report.status_mismatches == 0
    # identical selected-policy sequences: the live node's, the recorded topic's and the recorded diagnostics'
    assert report.selected == selected == [a["selected_policy"] for a in answers]
    # every nominal in the bag was sent and answered, each answer's /cmd carried the same command
    assert report.sent_nominals == topic_counts(bag)["/nominal_cmd"] == report.answered
    assert report.missing_outputs == 0 and report.dropped_by_node == 0 and report.cmd_mismatches == 0
    assert report.cmd_messages >= report.answered
    assert report.clock and report.lockstep and report.node == "spawned"


def test_another_alpha_fails_with_a_readable_diff(tmp_path, capsys, launch_domain_id):
    """The CLI with --spawn --override alpha=0.3: exit 1, the diff on stdout, the full report as JSON."""
    bag = DATA / "double_integrator.mcap"
    out_json = tmp_path / "report.json"
    code = replay_cli.main([str(bag), "--ros", "--spawn", "--clock", "--override", "alpha=0.3", "--rate", "2",
                    "--domain-id", str(launch_domain_id), "--report", str(out_json)])
    text = capsys.readouterr().out
    assert code == 1, text
    saved = json.loads(out_json.read_text())
    assert saved["passed"] is False and '{"alpha": 0.3}' in saved["parameters"]
    assert saved["max_abs_error"] > 1e-3 and len(saved["differences"]) >= 5 and saved["missing_outputs"] == 0
    assert f"FAIL: {saved['compared']} commands compared" in text and "over ROS (spawned, rate 2" in text
    lines = re.findall(r"^  command (\d+) \(t=[\d.]+ s\): recorded \[.*\], replayed \[.*\], \|du\| ", text, re.M)
    assert len(lines) == 10 and f"... and {len(saved['differences']) - 10} more" in text
    # each difference lists the command recorded in the bag for that answer, and |du| of the two it lists
    _, answers = _recorded(bag)
    for d in saved["differences"]:
        assert d["recorded_cmd"] == [float(v) for v in answers[d["index"]]["cmd"].split(",")]
        assert d["abs_du"] == pytest.approx(np.max(np.abs(np.subtract(d["recorded_cmd"], d["replayed_cmd"]))))
    assert saved["differences"][0]["index"] == int(lines[0])


def test_bag_without_input_topics_is_a_one_line_error(tmp_path, capsys):
    bag = tmp_path / "no_inputs.mcap"
    copy_bag(DATA / "double_integrator.mcap", bag, drop_topics=rr.INPUT_TOPICS)
    assert replay_cli.main([str(bag), "--ros", "--spawn", "--clock"]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and err[0].startswith("plcbf-replay: error: ") and "has no /state topic" in err[0], err


def test_no_running_node_is_a_one_line_error(tmp_path, capsys, ros_isolation):
    """Without --spawn the replay talks to a node you started: none on its domain says how to start one."""
    empty_domain = str(1 + (ros_isolation + 149) % 200)      # neither the in-process nor the launch tests' domain
    assert replay_cli.main([str(DATA / "double_integrator.mcap"), "--ros", "--clock", "--ready-timeout", "1",
                    "--domain-id", empty_domain]) == 2
    err = capsys.readouterr().err.strip().splitlines()
    assert len(err) == 1 and "no safety_filter node is ready after 1 s" in err[0] and "--spawn" in err[0], err
    assert replay_cli.main([str(DATA / "double_integrator.mcap"), "--ros", "--override", "alpha=1"]) == 2
    assert "add --spawn" in capsys.readouterr().err


class _A:
    """An answer as pair_live reads it."""

    def __init__(self, nominal, t, dropped_now=0):
        self.nominal, self.t, self.dropped_now = nominal, t, dropped_now


def test_live_answers_pair_by_order_value_and_the_nodes_dropped_count():
    a, b, c = (0.5, 0.0), (0.5, 0.1), (0.4, 0.1)
    sent = [a, a, a, a, b, c, b]
    sent_at = [0.0, 0.1, 0.2, 0.3, 0.4, 0.5, 0.6]
    # the node answered the 2nd a after passing over the 1st, then the 4th a passing over the 3rd, then b;
    # c was lost, then the last b
    answers = [_A(a, 0.15, 1), _A(a, 0.35, 1), _A(b, 0.45), _A(b, 0.65)]
    paired, stray = rr.pair_live(sent, answers, sent_at)
    assert {j: answers.index(x) for j, x in paired.items()} == {1: 0, 3: 1, 4: 2, 6: 3} and stray == 0
    # an answer cannot be for a nominal sent after it arrived; one that fits nothing is stray
    paired, stray = rr.pair_live([a, a], [_A(a, 0.05), _A(c, 0.2)], [0.0, 0.1])
    assert list(paired) == [0] and stray == 1


def test_recorded_answers_pair_with_the_newest_earlier_arrival():
    a, b = (0.5, 0.0), (0.5, 0.1)
    nominals = [(1, a), (2, a), (3, a), (5, b)]                 # a start-up run of a, answered once
    answers = [_A(a, 3.5), _A(b, 4.9)]                            # b's answer logged before b itself
    assert rr.pair_recorded(nominals, answers) == [2, 3]


def test_recorded_parameters_become_ros_parameter_values():
    """PyYAML read the recorded parameters: a plain -1.0e9 is a string there, a double for rcl's parser; a
    string PyYAML would read as a number ('12', '1.5') was quoted in the file and stays a string."""
    assert rr.ros_value({"state_lower": ["-1.0e9", -2.0, 1], "alpha": "1e-3", "name": "e5", "n": "12",
                         "label": "1.5", "flags": [True, False], "model_params": {"a_max": "2.5e1"}}) == \
        {"state_lower": [-1e9, -2.0, 1.0], "alpha": 1e-3, "name": "e5", "n": "12", "label": "1.5",
         "flags": [True, False], "model_params": {"a_max": 25.0}}


def test_free_run_realigns_only_an_answer_the_neighbouring_inputs_explain():
    """--free-run: a live answer computed from the next tick's state (a perception race) is realigned; the
    same answer 1e-6 off, or one from a state the node could not have had yet, is not."""
    from plcbf_ros.core.snapshot import make_snapshot
    from plcbf_ros.ros import conversions as conv

    bag = DATA / "double_integrator.mcap"
    filt, _ = rp._filter_for(bag, None)
    states, clouds, nominals = [], [], []          # (log time, value), read here independently of the replay
    for topic, _, t, msg in read_bag(bag, topics=["/state", "/obstacles", "/nominal_cmd"]):
        if topic == "/state":
            states.append((t, conv.state_from_joint_state(msg, filt.spec.model.state_names)))
        elif topic == "/obstacles":
            clouds.append((t, conv.obstacles_from_cloud(msg)))
        else:
            nominals.append((t, tuple(msg.data)))

    def core(u_nom, k):        # the core filter on the k-th recorded state and obstacle set
        x, obstacles = states[k][1], clouds[k][1]
        snap = make_snapshot(obstacles, 1.0, filt.spec.max_obstacles, reference_position=x[:2])
        u, info = filt.step(x, snap, np.array(u_nom))
        return np.asarray(u, float), filt.policy_names[int(info.selected)]

    block, base, _ = rr.node_parameters_for(bag)
    explain = rr._Explainer(bag, block, base, TOL)
    for j in range(len(nominals) // 2, len(nominals)):       # a nominal whose answer depends on the state
        t_nom, u_nom = nominals[j]
        k = max(i for i, (t, _) in enumerate(states) if t <= t_nom)
        (u_now, _), (u_next, policy_next) = core(u_nom, k), core(u_nom, k + 1)
        if np.max(np.abs(u_next - u_now)) > 1e-6:
            break
    race = rr.Answer(0.0, u_nom, u_next, policy_next, 0, True)
    assert explain(j, race, states[k + 1][0])                    # the node had the next state when it answered
    assert not explain(j, rr.Answer(0.0, u_nom, u_next + 1e-6, policy_next, 0, True), states[k + 1][0])
    u_later, policy_later = core(u_nom, k + 3)
    assert not explain(j, rr.Answer(0.0, u_nom, u_later, policy_later, 0, True), states[k + 1][0])
