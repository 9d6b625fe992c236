"""Golden bags (test/data/<scenario>.mcap, made by `python -m plcbf_ros.replay.golden --out test/data`).

Each bag is a few seconds of `plcbf-launch <scenario>`: the inputs the node received and the commands
it answered. Replaying them offline through the core filter must give the recorded commands and
selected policies. Tolerance 1e-9 per input: the filter is deterministic float64 code (eps 2.2e-16;
inputs up to 8000 N of highway force, one rounding is 2e-12 there). Where the bags were recorded the
replay gave max |du| 0 for two bags and 9e-16 for the quadrotor; on another host it is not bit for bit (measured
on 2026-12-15: max |du| 1.4e-13 double integrator, 1.2e-10 highway, 5.2e-12 quadrotor), and 1e-9 leaves
room for that rounding while any change of a gain or a parameter moves intervening commands by far
more (1e-3 and up, see the alpha test below). Bit for bit on the recording host: test_launch_e2e.py.
"""
import json
import re
from pathlib import Path

import pytest


from plcbf_ros.replay import cli as replay_cli  # noqa: E402
from plcbf_ros.launch.metadata import RUN_METADATA  # noqa: E402
from plcbf_ros.ros.bag import copy_bag, read_bag, read_metadata, topic_counts  # noqa: E402
from plcbf_ros.testing import replay_bag  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DATA = REPO / "test" / "data"
SCENARIOS = ("double_integrator", "highway", "quadrotor")
TOL = 1e-9


@pytest.fixture(scope="module")
def reports():
    return {}


def _report(reports, scenario):
    if scenario not in reports:
        reports[scenario] = replay_bag(DATA / f"{scenario}.mcap", tol=TOL)
    return reports[scenario]


def _recorded(bag):
    """(selected policies of the node's /safety_filter/selected_policy topic, its ok answers in /diagnostics)."""
    topics = ["/safety_filter/selected_policy", "/diagnostics"]
    selected, answers = [], []
    for topic, _, _, msg in read_bag(bag, topics=topics):
        if topic == topics[0]:
            selected.append(msg.data)
        else:
            answers += [{kv.key: kv.value for kv in st.values} for st in msg.status]
    return selected, [a for a in answers if a.get("cmd", "n/a") != "n/a" and a.get("status_code") == "0"]


def test_golden_bags_are_small_and_recorded_by_plcbf_launch():
    sizes = {s: (DATA / f"{s}.mcap").stat().st_size for s in SCENARIOS}
    assert sum(sizes.values()) < 2 * 1024 * 1024, sizes
    for scenario in SCENARIOS:
        meta = read_metadata(DATA / f"{scenario}.mcap")[RUN_METADATA]
        assert meta["scenario"] == scenario and "filter_parameters" in meta


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_golden_bag_replays_identically(reports, scenario):
    bag = DATA / f"{scenario}.mcap"
    report = _report(reports, scenario)
    selected, answers = _recorded(bag)
    assert report.passed, report.summary()
    # every ok answer of the node was compared (none skipped), and within the stated tolerance
    assert report.compared == len(answers) >= 50, report.summary()
    assert report.unmatched_nominal == 0 and report.missing_outputs == 0
    assert report.max_abs_error <= TOL and report.differences == []
    # input-order races between recorder and node are rare: a regression would not hide among them
    assert report.realigned <= max(3, report.compared // 50), report.summary()
    # the replayed selected-policy sequence is the one the node published on ~/selected_policy
    assert report.selected == selected == [a["selected_policy"] for a in answers]


@pytest.mark.parametrize("scenario", SCENARIOS)
def test_golden_bag_exercises_the_filter(scenario):
    """A golden bag where the filter never intervened could not catch a change of the QP or the CBF."""
    _, answers = _recorded(DATA / f"{scenario}.mcap")
    assert sum(a["intervening"] == "True" for a in answers) >= 10
    assert len({a["selected_policy"] for a in answers}) >= 2


def test_bag_with_another_alpha_gives_a_readable_diff(tmp_path, reports, capsys):
    src = DATA / "double_integrator.mcap"
    meta = read_metadata(src)[RUN_METADATA]
    params = json.loads(meta["filter_parameters"])
    assert params["alpha"] == 1.0
    bag = tmp_path / "alpha.mcap"
    copy_bag(src, bag, metadata={RUN_METADATA: dict(meta, filter_parameters=json.dumps(dict(params, alpha=0.3)))})
    assert topic_counts(bag) == topic_counts(src)
    report = replay_bag(bag, tol=TOL)
    assert not report.passed and report.compared == _report(reports, "double_integrator").compared
    assert report.max_abs_error > 1e-3 and len(report.differences) >= 5
    for d in report.differences:     # each line's |du| is that of the commands it lists
        assert d.abs_du == pytest.approx(max(abs(a - b) for a, b in zip(d.recorded_cmd, d.replayed_cmd)))
    text = report.summary(limit=3)
    assert text.startswith("FAIL: ") and f"max |du| {report.max_abs_error:.3g}" in text
    assert len(re.findall(r"^  command \d+ \(t=[\d.]+ s\): recorded \[.*\], replayed \[.*\], \|du\| ", text,
                          re.M)) == 3
    assert f"... and {len(report.differences) - 3} more" in text
    # the CLI: exit 0 (it ran), 1 with --check, the diff on stdout, the full report as JSON
    out_json = tmp_path / "report.json"
    assert replay_cli.main([str(bag), "--report", str(out_json)]) == 0
    assert "  command " in capsys.readouterr().out
    assert replay_cli.main([str(bag), "--check"]) == 1
    capsys.readouterr()
    saved = json.loads(out_json.read_text())
    assert saved["passed"] is False and len(saved["differences"]) == len(report.differences)
    assert saved["differences"][0]["abs_du"] == report.differences[0].abs_du


def test_overrides_and_another_library_report_policy_mismatches(tmp_path):
    src = DATA / "double_integrator.mcap"
    meta = read_metadata(src)[RUN_METADATA]
    params = json.loads(meta["filter_parameters"])
    library = [p for p in params["library"] if p["name"] != "up"]      # the node selected 'up' at times
    bag = tmp_path / "library.mcap"
    copy_bag(src, bag, metadata={RUN_METADATA: dict(meta, filter_parameters=json.dumps(dict(params,
                                                                                                library=library)))})
    report = replay_bag(bag, tol=TOL)
    assert not report.passed and report.policy_mismatches >= 1
    assert "selected-policy mismatches" in report.summary()
    assert any(d.recorded_policy == "up" and d.replayed_policy != "up" for d in report.differences)
    # the same what-if without rewriting the bag: overrides over the recorded parameters
    over = replay_bag(src, tol=TOL, overrides={"library": library}, max_policy_mismatches=10 ** 6)
    assert over.policy_mismatches == report.policy_mismatches and "with {" in over.parameters


def test_readme_example_runs(monkeypatch):
    """The five-line example of the README ("Two commands"; docs/replay.md has it too), executed as written."""
    text = (REPO / "README.md").read_text()
    block = re.search(r"```python\n(from plcbf_ros\.testing import replay_bag\n.*?)```", text, re.S)
    assert block, "README example of plcbf_ros.testing.replay_bag not found"
    code = block.group(1)
    assert len(code.strip().splitlines()) <= 6
    namespace = {}
    monkeypatch.chdir(REPO)
    exec(compile(code, "README.md", "exec"), namespace)
    tests = [f for name, f in namespace.items() if name.startswith("test_") and callable(f)]
    assert len(tests) == 1
    tests[0]()
