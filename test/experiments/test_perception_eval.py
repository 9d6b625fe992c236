"""plcbf-eval highway --perception: levels, the +robust row, level 0 = exact perception, the perception file."""
import json
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros.experiments import UsageError, cli
from plcbf_ros.experiments.perception_spec import at_scale, load_spec, split_robust
from plcbf_ros.models.vehicle import STATE_NAMES

STEPS = 120                     # 6 s: the obstacle is sensed (30 m) from about 4.4 s on


@pytest.fixture(scope="module")
def sweep(tmp_path_factory):
    out = tmp_path_factory.mktemp("perception")
    rc = cli.main(["highway", "--perception", "config/highway_perception.yaml", "--perception-scales", "0,2",
                   "--trials", "1", "--steps", str(STEPS), "--planner", "lane_keep", "--out", str(out),
                   "--methods", "PL-CBF:library", "PL-CBF:library+robust"])
    assert rc == 0
    return json.loads((out / "perception.json").read_text()), out


def test_level_zero_is_exact_perception_and_the_margin_vanishes(sweep):
    """At level 0 the perceived world is the truth: the row drives exactly the closed loop without a perception
    model (final x equal to the run without --perception, computed here); the +robust row, whose bounds are 0
    there, is reported as the same row (not run twice)."""
    from plcbf_ros.experiments.highway import trial

    data, _ = sweep
    trial.init_worker("config", "lane_keep")
    exact = trial.run_trial(("PL-CBF", "library", 0, 0, 10.0, STEPS))
    at0 = [r for r in data["rows"] if r["level"] == 0]
    assert [r["fallback"] for r in at0] == ["library", "library+robust"]
    for r in at0:
        assert r["progress"] == pytest.approx(exact.final_x, abs=1e-9)
        assert r["infeasible_steps"] == exact.infeasible_steps and r["progress_rel"] == pytest.approx(1.0)


def test_a_level_changes_the_closed_loop_and_the_files_are_written(sweep):
    data, out = sweep
    at2 = {r["fallback"]: r for r in data["rows"] if r["level"] == 2}
    at0 = {r["fallback"]: r for r in data["rows"] if r["level"] == 0}
    assert at2["library"]["progress"] != at0["library"]["progress"]          # the noise reached the loop
    assert at2["library+robust"]["progress"] != at2["library"]["progress"]   # and the margin changed it
    assert data["spec"]["file"] == "highway_perception.yaml"
    assert (out / "perception.png").stat().st_size > 0
    md = (out / "perception.md").read_text()
    assert "| 2 | PL-CBF:library+robust |" in md


def test_at_scale_multiplies_the_errors_and_the_bounds():
    spec = load_spec("config/highway_perception.yaml", STATE_NAMES)
    half = at_scale(spec, 0.5)
    assert half["perception"]["state_noise"]["px"] == pytest.approx(0.5 * spec["perception"]["state_noise"]["px"])
    assert half["perception"]["latency"] == pytest.approx(0.5 * spec["perception"]["latency"])
    for k, v in spec["robust"].items():
        assert half["robust"][k] == pytest.approx(0.5 * v) and v > 0
    assert split_robust("library+robust") == ("library", True) and split_robust("stop") == ("stop", False)


def test_the_map_flag_reaches_the_robust_filter_and_does_not_scale():
    """config/quadrotor_perception.yaml keeps the pillars exact: the +robust row's filter gets the flag
    (error_bound[3] = 1) at every level, the bounds scaled."""
    from plcbf_ros.experiments.perception_spec import robust_overrides
    from plcbf_ros.experiments.quadrotor.trial import PARAMS_ROW, filter_for
    from plcbf_ros.scenarios.quadrotor import STATE_NAMES as QUAD_STATES

    spec = at_scale(load_spec("config/quadrotor_perception.yaml", QUAD_STATES), 2.0)
    assert spec["fixed"] == {"map_obstacles_exact": True}
    filt = filter_for("PL-CBF", PARAMS_ROW + "quadrotor.yaml", Path("config"), robust_overrides(spec, True))
    np.testing.assert_allclose(np.asarray(filt.params.constraints.error_bound), [0.3, 0.3, 0.3, 1.0])


@pytest.mark.parametrize("text,match", [
    ("perception: {state_noise: {speed: 0.1}}\n", "unknown state"),
    ("robust: {position_error: 0.1}\n", "unknown key"),
    ("robust: {position_error_bound: -1}\n", "position_error_bound"),
    ("robust: {map_obstacles_exact: 1}\n", "map_obstacles_exact: must be true or false"),
    ("robust: {position_error_bound: true}\n", "position_error_bound: must be a number"),
    ("sensors: {}\n", "unknown section"),
])
def test_a_bad_perception_file_is_refused_by_name(tmp_path, text, match):
    f = tmp_path / "p.yaml"
    f.write_text(text)
    with pytest.raises(UsageError, match=match):
        load_spec(f, STATE_NAMES)


def test_the_cli_reports_a_bad_file_in_one_line(tmp_path, capsys):
    rc = cli.main(["highway", "--perception", str(tmp_path / "missing.yaml"), "--trials", "1"])
    assert rc == 1 and "no such file" in capsys.readouterr().err
    assert np.isfinite(rc)
