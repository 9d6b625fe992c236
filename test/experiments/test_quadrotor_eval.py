"""plcbf-eval quadrotor on one short trial: the files and rows of Table II, counted from the trials."""
import json
import re
import time

import numpy as np
import pytest

from plcbf_ros.experiments.cli import main
from plcbf_ros.experiments.quadrotor.evaluate import PAPER, methods_for, summarize, TrialResult


def test_eval_one_short_trial(tmp_path, capsys):
    out = tmp_path / "t2"
    t0 = time.perf_counter()
    assert main(["quadrotor", "--trials", "1", "--steps", "12", "--policies", "4", "--stop-variant", "4",
                 "--baselines", "mps,gatekeeper,backup_cbf,pcbf,mi_mpc", "--mi-mpc-policies", "4",
                 "--out", str(out)]) == 0
    wall_ms = (time.perf_counter() - t0) * 1e3
    printed = capsys.readouterr().out
    # the plan first (7 rows x 1 trial), the output files last
    assert printed.startswith("plcbf-eval quadrotor: 7 rows, 7 episodes of up to 12 steps"), printed[:200]
    assert f"wrote {out / 'results.md'}" in printed.splitlines()[-1]
    # the row plan: every row by name, a rough estimate, what the progress counters mean
    plan = printed.splitlines()[1:4]
    assert plan[0] == ("  rows (7, --policies, --stop-variant, --baselines, --params): MPS:retrace gatekeeper:retrace "
                       "Backup CBF:retrace PCBF:retrace MI-MPC:P=4 PL-CBF:P=4 PL-CBF+stop:P=4"), plan
    assert plan[1].startswith("  rough estimate 0m42s: each worker compiles") and "crashed: episodes" in plan[2]
    progress = [ln for ln in printed.splitlines() if ln.startswith("  [")]
    assert len(progress) == 7 and all(re.search(r"-> (ok|collision), no certified policy in \d+ of \d+ steps$", ln)
                                      for ln in progress), progress
    rows = json.loads((out / "results.json").read_text())
    trials = json.loads((out / "trials.json").read_text())
    assert [(r["method"], r["fallback"]) for r in rows] == [("MPS", "retrace"), ("gatekeeper", "retrace"),
                                                            ("Backup CBF", "retrace"), ("PCBF", "retrace"),
                                                            ("MI-MPC", "P=4"), ("PL-CBF", "P=4"),
                                                            ("PL-CBF+stop", "P=4")]
    assert [r["policies"] for r in rows] == [None, None, None, None, 5, 5, 6]
    for r in rows:
        t = [tr for tr in trials if tr["method"] == r["method"] and tr["fallback"] == r["fallback"]]
        assert len(t) == 1 and r["trials"] == 1
        assert 1 <= t[0]["steps"] <= 12
        assert r["steps"] == t[0]["steps"]
        assert r["collisions"] == int(t[0]["failure"] == "collision")
        assert r["infeasible"] == int(t[0]["infeasible_steps"] > 0)
        assert r["fail_or_infeasible"] == int(t[0]["failure"] is not None or t[0]["infeasible_steps"] > 0)
        # 12 steps from rest at the start: the robot cannot have reached the first waypoint (20 m away)
        assert t[0]["waypoint_index"] == 1
        assert np.hypot(t[0]["final_xy"][0] - 10.0, t[0]["final_xy"][1] - 10.0) < 5.0
    # milliseconds per step of this run (p50 of the steps after the first): at least half of each row's
    # steps took p50 or more, and all of them fit in the run's wall time
    assert 0 < sum(r["ms_p50"] * ((r["steps"] - 1) // 2) for r in rows) <= wall_ms
    md = (out / "results.md").read_text()
    assert "PL-CBF | P=4 (5)" in md and f"{PAPER['PL-CBF:P=4'][0]}/100" in md


def _trial(method, fallback, trial, failure, lost):
    return TrialResult(method, fallback, trial, failure, lost, 0, 10, [1.0, 3.0], 0.5, [0, 0], 1, 2, 0, np.inf,
                       -1 if lost == 0 else 3)


def test_summary_counts_collisions_and_lost_certificates_separately():
    res = [_trial("PL-CBF", "P=8", 0, None, 0), _trial("PL-CBF", "P=8", 1, None, 4),
           _trial("PL-CBF", "P=8", 2, "collision", 0), _trial("PL-CBF", "P=8", 3, "collision", 7)]
    (row,) = summarize(res, methods_for([8], [], baselines=()))
    assert (row["collisions"], row["infeasible"], row["fail_or_infeasible"]) == (2, 2, 3)
    assert row["infeasible_steps"] == 11 and row["failed_trials"] == [2, 3]
    assert row["ms_p50"] == 2.0 and row["policies"] == 9


def test_route_progress_by_hand():
    from plcbf_ros.experiments.quadrotor.trial import route_progress
    from plcbf_ros.scenarios.quadrotor import WAYPOINTS

    assert route_progress(WAYPOINTS, 1, (12.5, 11.0)) == 2.5            # 2.5 m along (10,10) -> (30,10)
    assert route_progress(WAYPOINTS, 1, (5.0, 12.0)) == 0.0             # behind the start: clipped
    assert route_progress(WAYPOINTS, 2, (29.0, 20.0)) == 30.0           # 20 m + 10 m along (30,10) -> (30,30)
    assert route_progress(WAYPOINTS, 8, (90.0, 95.0)) == 160.0          # beyond the goal: the route's 8 x 20 m


def test_params_file_row_is_the_files_filter(tmp_path):
    """--params FILE --policies '' --baselines '': only the file's row, named after the file; the file
    written here is the P = 4 row's parameters (the row test_eval_one_short_trial compiles), so the two
    rows agree trial for trial."""
    import yaml

    from plcbf_ros.config import resolve_path

    src = resolve_path("quadrotor.yaml", key="config")
    data = yaml.safe_load(src.read_text())
    params = data["/**/safety_filter"]["ros__parameters"]
    params.update(method="pl_cbf", library_count=4,
                  library_file=str(resolve_path("quadrotor_library.yaml", base_dir=src.parent)))
    f = tmp_path / "my_filter.yaml"
    f.write_text(yaml.safe_dump(data))
    out = tmp_path / "o"
    assert main(["quadrotor", "--params", str(f), "--policies", "", "--baselines", "", "--trials", "1",
                 "--steps", "8", "--out", str(out)]) == 0
    (row,) = json.loads((out / "results.json").read_text())
    assert row["method"] == "my_filter" and row["fallback"] == f"params={f.resolve()}"
    assert "| my_filter | params my_filter.yaml |" in (out / "results.md").read_text()
    assert main(["quadrotor", "--policies", "4", "--baselines", "", "--trials", "1", "--steps", "8",
                 "--out", str(tmp_path / "p")]) == 0
    a, = [t for t in json.loads((out / "trials.json").read_text())]
    b, = [t for t in json.loads((tmp_path / "p" / "trials.json").read_text())]
    for k in ("steps", "min_clearance", "final_xy", "infeasible_steps", "fallback_steps", "progress_m"):
        assert a[k] == b[k], k


def test_the_estimate_is_compiles_plus_steps_over_the_workers():
    from plcbf_ros.experiments.campaign import estimate_s

    # 13 rows compiled by each of 2 workers at 6 s, 650 episodes x 280 steps x 8 ms shared by the 2
    assert estimate_s(13, 650, 280, 2, 6.0, 8.0) == pytest.approx(13 * 6.0 + 650 * 280 * 0.008 / 2)
    assert estimate_s(13, 1, 280, 4, 6.0, 8.0) == pytest.approx(13 * 6.0 + 280 * 0.008)   # 1 episode: 1 worker
