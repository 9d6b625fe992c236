"""plcbf-eval quadrotor on one short trial: the files and rows of Table II, counted from the trials."""
import json
import time

import numpy as np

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
