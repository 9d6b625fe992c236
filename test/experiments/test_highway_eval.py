"""`plcbf-eval highway` (plcbf_ros/experiments/cli.py -> eval/highway_eval.py): one trial per method, output files."""
import json
import time

import pytest

from plcbf_ros.experiments import cli

EXPECTED = [(m, fb) for m in ("MPS", "gatekeeper", "Backup CBF", "PCBF") for fb in ("stop", "left", "right")] + \
    [("PL-CBF", "library")]
KEYS = {"method", "fallback", "trials", "failures", "infeasible", "ms_p50", "ms_mean"}
# Seed 0, trial 0 is the Fig. 2 layout of docs/reproduce.md (centre obstacle at x = 80.1 m, left lane blocked at
# 76.7 m): stop hits the centre obstacle and the left lane change leaves the road on the ice (MPS,
# Backup CBF, PCBF alike), the right lane change passes, gatekeeper keeps its commitment straight on
# into the centre obstacle, the library passes. (failure, certificate lost in some step) per row:
OUTCOME = {("MPS", "stop"): ("collision", 1), ("MPS", "left"): ("off_road", 1), ("MPS", "right"): (None, 1),
           ("gatekeeper", "stop"): ("collision", 1), ("gatekeeper", "left"): ("collision", 1),
           ("gatekeeper", "right"): ("collision", 1),
           ("Backup CBF", "stop"): ("collision", 1), ("Backup CBF", "left"): ("off_road", 1),
           ("Backup CBF", "right"): (None, 0),
           ("PCBF", "stop"): ("collision", 1), ("PCBF", "left"): ("off_road", 1), ("PCBF", "right"): (None, 0),
           ("PL-CBF", "library"): (None, 0)}


@pytest.fixture(scope="module")
def eval_out(tmp_path_factory):
    out = tmp_path_factory.mktemp("highway_eval")
    t0 = time.perf_counter()
    rc = cli.main(["highway", "--trials", "1", "--out", str(out), "--workers", "1"])
    return out, rc, time.perf_counter() - t0


def test_results_json_rows(eval_out):
    out, rc, wall_s = eval_out
    assert rc == 0
    rows = json.loads((out / "results.json").read_text())
    assert [(r["method"], r["fallback"]) for r in rows] == EXPECTED
    for r in rows:
        assert KEYS <= set(r), r
        assert r["trials"] == 1
        failure, lost = OUTCOME[(r["method"], r["fallback"])]
        assert (r["failures"], r["infeasible"], r["qp_fallback"]) == (int(failure is not None), lost, 0), r
        assert (r["infeasible_steps"] > 0) == bool(lost) and r["qp_fallback_steps"] == 0
        assert r["infeasible_steps"] <= r["steps"]
    # the step times are milliseconds of this run: all the rows' filter steps fit in its wall time
    assert 0 < sum(r["ms_mean"] * r["steps"] for r in rows) <= wall_s * 1e3


def test_results_md_table(eval_out):
    out, _, _ = eval_out
    md = (out / "results.md").read_text()
    table = [ln for ln in md.splitlines() if ln.startswith("| ") and not ln.startswith("| Algorithm")]
    assert len(table) == len(EXPECTED), md
    for line, (method, fb) in zip(table, EXPECTED):
        cells = [c.strip() for c in line.strip("|").split("|")]
        assert cells[0] == method
        assert cells[1] == ("Pi" if fb == "library" else f"pi_{fb}")
        assert cells[2].split(" ")[0] == f"{int(OUTCOME[(method, fb)][0] is not None)}/1"


def test_trials_json_records(eval_out):
    out, _, _ = eval_out
    trials = json.loads((out / "trials.json").read_text())
    assert len(trials) == len(EXPECTED)
    assert sorted((t["method"], t["fallback"]) for t in trials) == sorted(EXPECTED)
    rows = {(r["method"], r["fallback"]): r for r in json.loads((out / "results.json").read_text())}
    for t in trials:
        assert t["trial"] == 0 and t["v_ref"] == 10.0
        assert t["steps"] <= 280
        assert (t["failure"] is not None) == (rows[(t["method"], t["fallback"])]["failures"] == 1)
        assert t["failure"] == OUTCOME[(t["method"], t["fallback"])][0]
        if t["failure"] is None:
            assert t["steps"] == 280 and t["final_x"] > 100.0


def test_fallback_counting_separates_lost_certificates_from_qp_fallbacks():
    from plcbf_ros.core.status import Status
    from plcbf_ros.experiments.trials import count_fallbacks

    H = [[0.2, -1.0], [-0.1, -0.3], [0.05, -2.0], [-0.2, 0.0], [0.3, 0.1]]
    status = [Status.OK, Status.NO_SAFE_POLICY, Status.QP_INFEASIBLE, Status.QP_INFEASIBLE, Status.OK]
    # step 1: no policy certified; step 2: certified, QP infeasible; step 3: H = 0 is not certified
    assert count_fallbacks(H, [int(s) for s in status]) == (2, 1)


def test_per_layout_sweep_stops_at_each_layouts_first_failure(tmp_path):
    """--sweep-vref --per-layout on layout 0 of seed 0 with the grid 10, 20, 10.5 m/s (given out of order on
    purpose): the paper's library passes at 10 (Table I) and collides at 20 m/s (its physical limit, 19.5 m/s,
    docs/highway_speed.md, is below); the scan stops there, so 10.5, which it would pass, is not run and
    v_ref^max is 10. Every trial run goes to the stream, with the record of its episode."""
    from plcbf_ros.experiments.campaign import TrialStream
    from plcbf_ros.experiments.highway.evaluate import PAPER_GRID, parse_grid, sweep_vref_layouts
    from plcbf_ros.experiments.highway.trial import TrialResult

    assert parse_grid("10:20:0.5") == tuple(10.0 + 0.5 * k for k in range(21))
    assert parse_grid("0.25:10:0.25") == PAPER_GRID
    from plcbf_ros.config import resolve_path

    seen = []
    stream = TrialStream(tmp_path / "trials.jsonl", TrialResult)
    res = sweep_vref_layouts("PL-CBF", "library", 1, 0, str(resolve_path("highway.yaml", key="config").parent),
                             "mpcc", 1, seen.append, (10.0, 20.0, 10.5), stream=stream)
    stream.close()
    assert res == [{"trial": 0, "vref_max": 10.0, "failed_at": 20.0, "failure": "collision"}]
    assert [r.v_ref for r in seen] == [10.0, 20.0]
    recs = [json.loads(line) for line in (tmp_path / "trials.jsonl").read_text().splitlines()]
    assert [(r["job"][4], r["result"]["failure"]) for r in recs] == [(10.0, None), (20.0, "collision")]
    # the 10 m/s trial ran its 280 steps and ended past the obstacles (x 80.1 m); the 20 m/s one stopped at the hit
    assert recs[0]["result"]["steps"] == 280 and recs[0]["result"]["final_x"] > 85.0
    assert recs[1]["result"]["steps"] < 280
