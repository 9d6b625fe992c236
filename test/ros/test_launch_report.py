"""plcbf-launch's words and pictures, without processes: the progress line, the closing summary, the
filter's --ros-args (config_dir), and run.png's series and legends."""
import io

import numpy as np
import pytest

from plcbf_ros.eval import plots
from plcbf_ros.eval.launch import filter_args
from plcbf_ros.eval.launch_report import Progress, progress_line, status_counts, summary_lines
from plcbf_ros.scenarios.double_integrator import DoubleIntegratorWorld
from plcbf_ros.scenarios.highway import HighwayWorld

SUMMARY = {"collided": False, "goal_reached": None, "steps": 280, "min_clearance_m": 0.16, "commands": 294,
           "interventions": 31, "filter_ms_p50": 1.5, "filter_ms_p99": 9.8, "e2e_ms_p99": None,
           "missed_commands": 0, "status_counts": {"0 ok": 291, "13 stale nominal": 3}}


def test_summary_prints_goal_only_where_the_scenario_has_one():
    text = "\n".join(summary_lines(SUMMARY))
    assert "goal_reached" not in text                       # the highway: no goal
    assert "intervening=31/294 commands" in text and "e2e p99 n/a ms" in text
    assert "status: 0 ok x291, 13 stale nominal x3" in text
    assert "goal_reached=True" in "\n".join(summary_lines(dict(SUMMARY, goal_reached=True)))


def test_status_counts_name_every_code():
    diags = [{"status_code": "0", "cmd": "0,0"}, {"status_code": "0", "cmd": "0,0"},
             {"status_code": "13", "cmd": "0,0"}, {"status_code": "14"}]      # the last: a status tick, no command
    assert status_counts(diags) == {"0 ok": 2, "13 stale nominal": 1}


class _Tty(io.StringIO):
    def isatty(self):
        return True


def test_progress_rewrites_on_a_terminal_and_prints_lines_in_a_log():
    log = io.StringIO()
    p = Progress(log)
    p.show("a")
    p.show("b")
    p.end()
    assert log.getvalue() == "a\nb\n"                       # no carriage returns running together
    tty = _Tty()
    p = Progress(tty)
    p.show("a")
    p.show("b")
    p.end()
    assert tty.getvalue() == "\ra\rb\n"


def test_progress_line_uses_the_diagnostics_words():
    line = progress_line("highway", 3.0, 20, 5, {"selected_policy": "stop", "intervening": "False"})
    assert "selected_policy stop" in line and "intervening False" in line
    assert "waiting for the first command" in progress_line("highway", 1.0, 1, 0, None)


def test_filter_args_pass_the_params_folder_as_config_dir(tmp_path):
    params = tmp_path / "cfg" / "p.yaml"
    params.parent.mkdir()
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    model: double_integrator\n")
    assert filter_args(params) == ["--params-file", str(params), "-p", f"config_dir:={params.parent}"]
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    config_dir: /x\n")
    assert filter_args(params) == ["--params-file", str(params)]       # the file's own config_dir wins


def _diag(code, sel, cmd, nominal=None, H=1.0, intervening="True"):
    d = {"status_code": code, "selected_policy": sel, "cmd": cmd, f"H.{sel}": repr(H), "intervening": intervening}
    if nominal is not None:
        d["nominal"] = nominal
    return d


def test_command_series_scales_each_input_by_its_half_width():
    box = (["delta_dot", "tau_dot"], np.array([-0.5, -2000.0]), np.array([0.5, 2000.0]))
    diags = [_diag("0", "stop", "0.25,1000.0", "0.0,0.0", H=2.0), {"status_code": "0"},     # a status tick
             _diag("0", "left", "0.0,0.0", "0.0,0.0", H=3.0, intervening="False"),
             _diag("13", "stop", "0.0,-1.0")]                                              # timer fallback: left out
    s = plots.command_series(diags, box)
    np.testing.assert_allclose(s["scaled"], [[0.5, 0.5], [0.0, 0.0]])
    np.testing.assert_allclose(s["H"], [2.0, 3.0])
    assert s["selected"] == ["stop", "left"] and list(s["intervening"]) == [True, False]


def _style(artist):
    import matplotlib.colors as mcolors

    color = artist.get_edgecolor() if hasattr(artist, "get_edgecolor") else artist.get_color()
    return (type(artist).__name__, mcolors.to_hex(color, keep_alpha=False), str(artist.get_linestyle()))


def _legend_texts(fig):
    return {t.get_text() for ax in fig.axes if ax.get_legend() for t in ax.get_legend().get_texts()}


@pytest.mark.parametrize("world", [DoubleIntegratorWorld(), HighwayWorld()], ids=["double_integrator", "highway"])
def test_run_png_has_a_legend_for_every_mark(tmp_path, monkeypatch, world):
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    n = len(world.state_names)
    traj = np.zeros((5, n))
    diags = [_diag("0", "stop", "0.1,0.0", "0.0,0.0")] * 5
    plots.plot_run(tmp_path / "run.png", world, traj, diags, clearance=[1.0] * 5,
                   input_box=(["a", "b"], np.array([-1.0, -1.0]), np.array([1.0, 1.0])))
    assert (tmp_path / "run.png").read_bytes()[:8] == b"\x89PNG\r\n\x1a\n"
    (fig,) = figs
    texts = _legend_texts(fig)
    for ax in fig.axes:      # every mark is in the legend, or drawn like one that is (the second road edge)
        artists = list(ax.patches) + list(ax.lines)
        styles = {_style(a) for a in artists if a.get_label() in texts}
        missing = [a for a in artists if a.get_label() not in texts and _style(a) not in styles]
        assert not missing, (ax.get_title(), [_style(a) for a in missing])
    assert "obstacle + robot radius (robot centre stays outside)" in texts
    assert {"H_T of selected_policy (left axis)", "true clearance (right axis)"} <= texts
    assert all(ax.get_xlabel() in ("time [s]", "x [m]") for ax in fig.axes if ax.get_ylabel() != "true clearance [m] (simulator)")
