"""Batched Monte Carlo (experiments/quadrotor/batched.py) vs the per-trial runner on the same seeds, trial by trial."""
import json

import numpy as np
import pytest

from plcbf_ros.config import resolve_path
from plcbf_ros.experiments.quadrotor import batched as batched_mc
from plcbf_ros.experiments.quadrotor import trial as qe

CONFIG_DIR = str(resolve_path("quadrotor.yaml", key="config").parent)
STEPS = 30


@pytest.mark.parametrize("method,fallback", [("PL-CBF", "P=4"), ("gatekeeper", "retrace")])
def test_batched_rows_agree_with_per_trial_runs(method, fallback):
    trials = [0, 3]
    batched = batched_mc.run_row(method, fallback, trials, 0, STEPS, 13.0, CONFIG_DIR)
    qe.init_worker(CONFIG_DIR)
    for b in batched:
        r = qe.run_trial((method, fallback, b.trial, 0, STEPS, 13.0))
        assert (b.failure, b.steps, b.infeasible_steps, b.qp_fallback_steps, b.waypoint_index, b.max_sensed) == \
            (r.failure, r.steps, r.infeasible_steps, r.qp_fallback_steps, r.waypoint_index, r.max_sensed)
        np.testing.assert_allclose(b.final_xy, r.final_xy, atol=1e-8)
        assert b.min_clearance == pytest.approx(r.min_clearance, abs=1e-8)
        assert b.first_lost_step == r.first_lost_step
        # progress: the batched runner's running sums against the per-trial runner's recorded episode
        assert (b.waypoints_reached, b.fallback_steps, b.goal_step) == (r.waypoints_reached, r.fallback_steps,
                                                                        r.goal_step)
        assert b.progress_m == pytest.approx(r.progress_m, abs=1e-8) and b.progress_m > 0
        assert b.mean_speed == pytest.approx(r.mean_speed, abs=1e-8) and b.mean_speed > 0


def test_cli_batched_writes_the_table(tmp_path, capsys):
    from plcbf_ros.experiments.cli import main

    assert main(["quadrotor", "--batched", "--trials", "2", "--steps", "20", "--policies", "4", "--baselines", "mps",
                 "--out", str(tmp_path)]) == 0
    rows = json.loads((tmp_path / "results.json").read_text())
    assert [(r["method"], r["fallback"], r["trials"]) for r in rows] == [("MPS", "retrace", 2), ("PL-CBF", "P=4", 2)]
    capsys.readouterr()
    assert main(["quadrotor", "--batched", "--trials", "1", "--steps", "5", "--policies", "", "--baselines", "mi_mpc",
                 "--out", str(tmp_path)]) == 1
    err = capsys.readouterr().err
    assert err.startswith("--batched: row MI-MPC:P=64 has no batched step") and err.count("\n") == 1
