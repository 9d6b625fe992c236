"""plcbf-launch's words and pictures, without processes: the progress line, the closing summary, the
command accounting (missed / dropped nominals), the exit status, the filter's --ros-args (config_dir),
and run.png's series, legends and intervention zoom."""
import io

import numpy as np
import pytest
from hypothesis import given, settings
from hypothesis import strategies as st

from plcbf_ros.launch import run_plot as plots
from plcbf_ros.launch.cli import EXIT_COLLIDED, EXIT_FAILED, EXIT_OK, exit_status, filter_args
from plcbf_ros.launch.report import Progress, command_accounting, progress_line, status_counts, summary_lines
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
    # the tolerance the simulator counts a goal as reached within (the path may stop short by that much)
    assert "goal_reached=True (within 0.5 m)" in "\n".join(
        summary_lines(dict(SUMMARY, goal_reached=True, goal_tolerance_m=DoubleIntegratorWorld.goal_tolerance)))
    world = DoubleIntegratorWorld()
    assert world.goal_reached(np.r_[np.asarray(world.goal) + [0.49, 0.0], 0, 0]) and not world.goal_reached(
        np.r_[np.asarray(world.goal) + [0.51, 0.0], 0, 0])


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


def test_summary_prints_dropped_beside_missed_and_the_failure_first():
    text = "\n".join(summary_lines(dict(SUMMARY, nominals_dropped=7)))
    assert "missed=0 dropped=7" in text
    assert "dropped=0" in "\n".join(summary_lines(SUMMARY))             # an older summary: no key
    failure = {"process": "simulator", "signal": "SIGKILL", "exit_code": None, "episode_time_s": 1.25,
               "commands_answered": 26, "message": "simulator killed by SIGKILL before it wrote sim_summary.json"}
    lines = summary_lines(dict(SUMMARY, failure=failure, collided=None))
    assert lines[0] == ("  FAILED: simulator killed by SIGKILL before it wrote sim_summary.json "
                        "(episode time 1.25 s, 26 commands answered)")
    assert "collided=unknown (no simulator summary)" in lines[1]
    lines = summary_lines(dict(SUMMARY, interrupted=True, interrupted_by="SIGTERM"))
    assert lines[0].startswith("  interrupted by SIGTERM")


def test_exit_status_tells_a_collision_a_failed_node_and_a_signal_apart():
    assert exit_status(dict(SUMMARY, failure=None, interrupted=False)) == EXIT_OK == 0
    assert exit_status(dict(SUMMARY, collided=True, failure=None)) == EXIT_COLLIDED == 1
    assert exit_status(dict(SUMMARY, collided=None, failure={"process": "safety_filter"})) == EXIT_FAILED == 3
    assert exit_status(dict(SUMMARY, interrupted=True, interrupted_by="SIGTERM")) == 143
    assert exit_status(dict(SUMMARY, interrupted=True, interrupted_by="SIGINT")) == 130


# ---------------------------------------------------------------- command accounting (missed vs dropped)

def _answer(cumulative, now):
    return {"status_code": "0", "cmd": "0,0", "nominal_dropped": str(cumulative), "nominal_dropped_now": str(now)}


def test_drops_at_the_first_answer_are_not_counted_twice():
    """2 nominals sent before the filter matched the planner, 3 queued behind its first answer (dropped
    there), then 10 answers of which two skipped 1 and 3 older nominals, and 1 nominal lost: 1 missed."""
    diags = [_answer(3, 3)] + [_answer(3, 0)] * 4 + [_answer(4, 1)] + [_answer(4, 0)] * 3 + [_answer(7, 3)] \
        + [_answer(7, 0)]
    nominals = 2 + 3 + 1 + (9 + 1 + 3) + 1          # startup, first answer, later answers + their drops, lost
    out = command_accounting(nominals, cmds=10, startup_unanswered=2 + 3, diags=diags)
    assert out == {"nominals_dropped": 7, "timer_commands": 0, "missed_commands": 1}


def test_an_older_filter_without_the_keys_counts_no_drops():
    diags = [{"status_code": "0", "cmd": "0,0"}] * 95 + [{"status_code": "13", "cmd": "0,0"}]
    out = command_accounting(100, cmds=96, startup_unanswered=3, diags=diags)
    # the recorder's formula: no drop, and no way to tell the status timer's commands from answers
    assert out == {"nominals_dropped": 0, "timer_commands": 0, "missed_commands": 100 - 3 - 96}


@st.composite
def _traces(draw):
    """A run as the filter serves it, with the truth: nominals lost before the filter matched the planner,
    k queued behind its first answer (dropped there; 0 for an older filter, which answers each), then
    events: an answer that skipped d older queued nominals (d = 0 for an older filter), a nominal lost on
    the way, a status-timer fallback (a cmd that answers nothing; only with a newer filter, whose answers
    carry nominal_dropped_now), a status-only diagnostic."""
    newer = draw(st.booleans())
    lost_at_startup = draw(st.integers(0, 4))
    first_drops = draw(st.integers(0, 4)) if newer else 0
    drop = st.integers(0, 3) if newer else st.just(0)
    kinds = [st.tuples(st.just("answer"), drop), st.just(("lost", 0)), st.just(("status", 0))]
    if newer:
        kinds.append(st.just(("timer", 0)))
    events = draw(st.lists(st.one_of(*kinds), max_size=40))
    return newer, lost_at_startup, first_drops, events


@settings(max_examples=200, deadline=None)
@given(_traces())
def test_missed_counts_exactly_the_nominals_that_got_no_answer_and_no_reported_drop(trace):
    newer, lost_at_startup, first_drops, events = trace
    total = first_drops
    keys = (lambda now: {"nominal_dropped": str(total), "nominal_dropped_now": str(now)}) if newer else (lambda now: {})
    diags = [{"status_code": "0", "cmd": "0,0"} | keys(first_drops)]
    nominals = lost_at_startup + first_drops + 1
    cmds, lost_later = 1, 0
    for kind, d in events:
        if kind == "answer":
            total += d
            nominals += d + 1
            cmds += 1
            diags.append({"status_code": "0", "cmd": "0,0"} | keys(d))
        elif kind == "lost":
            nominals += 1
            lost_later += 1
        elif kind == "timer":
            cmds += 1
            diags.append({"status_code": "13", "cmd": "0,0", "nominal_dropped": str(total)})
        else:
            diags.append({"status_code": "0"} | ({"nominal_dropped": str(total)} if newer else {}))
    # the recorder: every nominal pending when the first cmd arrived, but the one it answered
    out = command_accounting(nominals, cmds, lost_at_startup + first_drops, diags)
    assert out["missed_commands"] == lost_later
    assert out["nominals_dropped"] == total
    assert out["timer_commands"] == sum(kind == "timer" for kind, _ in events)


# ---------------------------------------------------------------- run.png: the intervention zoom

def test_intervention_window_spans_the_changes_with_a_margin():
    t = np.arange(400) * 0.05
    on = (t >= 5.0) & (t <= 7.0)
    assert plots.intervention_window(t, on, 19.95) == pytest.approx((4.0, 8.0))          # margin: at least 1 s
    on = (t >= 2.0) & (t <= 12.0)
    assert plots.intervention_window(t, on, 19.95) == pytest.approx((0.5, 13.5))         # 15 % of 10 s
    on = t >= 19.0
    assert plots.intervention_window(t, on, 19.95) == pytest.approx((18.0, 19.95))       # clipped to the run
    assert plots.intervention_window(t, np.zeros(400, bool), 19.95) is None


def test_intervening_runs_cover_each_changed_command():
    t = np.arange(6) * 0.1
    runs = plots.intervening_runs(t, np.array([False, True, True, False, True, True]), 0.1)
    np.testing.assert_allclose(runs, [(0.05, 0.25), (0.35, 0.55)])
    assert plots.intervening_runs(t, np.zeros(6, bool), 0.1) == []


def _figure(tmp_path, monkeypatch, diags, world=None, note=None):
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    world = world or DoubleIntegratorWorld()
    traj = np.zeros((len(diags), len(world.state_names)))
    plots.plot_run(tmp_path / "run.png", world, traj, diags, clearance=[1.0] * len(diags),
                   input_box=(["ax", "ay"], np.array([-0.5, -0.5]), np.array([0.5, 0.5])), note=note)
    (fig,) = figs
    return fig


def test_run_png_zooms_on_the_window_where_the_filter_intervened(tmp_path, monkeypatch):
    changed = set(range(100, 120))             # t = 5.0 .. 5.95 s of a 20 s run
    diags = [dict(_diag("0", "stop", "0.25,0.0" if k in changed else "0.0,0.0", "0.0,0.0",
                        intervening=str(k in changed)), _t=k * 0.05) for k in range(400)]
    fig = _figure(tmp_path, monkeypatch, diags)
    assert fig._suptitle.get_text().startswith("the filter intervened on 20 of 400 commands, between t = 5.00 and 5.95 s")
    zoom = {ax.get_title(): ax for ax in fig.axes if ax.get_title().startswith("zoom:")}
    assert set(zoom) == {"zoom: selected_policy, changed commands in red", "zoom: intervention per input",
                         "zoom: certificate and true clearance"}
    for ax in zoom.values():
        assert ax.get_xlim() == pytest.approx((4.0, 6.95))
    # intervention normalised by the half-width (0.25 / 0.5), the zoom's y-range fitted to it
    lo, hi = zoom["zoom: intervention per input"].get_ylim()
    assert lo < 0.0 and 0.5 < hi < 0.6
    # the selected_policy panels mark the changed steps: one band over the 20 changed commands
    bands = [p for p in zoom["zoom: selected_policy, changed commands in red"].patches
             if p.get_label() == "steps where the filter changed the command"]
    assert len(bands) == 1
    full = next(ax for ax in fig.axes if ax.get_title().startswith("selected_policy"))
    (red,) = [ln for ln in full.lines if ln.get_label() == "intervening True (command changed)"]
    np.testing.assert_allclose(red.get_xdata(), [k * 0.05 for k in sorted(changed)])


def test_run_png_says_when_the_filter_never_intervened(tmp_path, monkeypatch):
    diags = [dict(_diag("0", "stop", "0.0,0.0", "0.0,0.0", intervening="False"), _t=k * 0.05) for k in range(50)]
    fig = _figure(tmp_path, monkeypatch, diags)
    assert fig._suptitle.get_text() == "the filter never intervened: none of the 50 commands was changed (no zoom row)"
    assert not [ax for ax in fig.axes if ax.get_title().startswith("zoom:")]
    fig = _figure(tmp_path, monkeypatch, diags, note="run FAILED: simulator killed by SIGKILL")
    assert fig._suptitle.get_text().splitlines()[1] == "run FAILED: simulator killed by SIGKILL"


def test_filter_args_pass_the_control_period_unless_the_file_sets_one(tmp_path):
    params = tmp_path / "p.yaml"
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    config_dir: /x\n")
    assert filter_args(params, 0.025) == ["--params-file", str(params), "-p", "control_period:=0.025"]
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    config_dir: /x\n    control_period: 0.1\n")
    assert filter_args(params, 0.025) == ["--params-file", str(params)]


def _timed(t, gap_ms, misses, met="True", stall=None, longest=None, periods=0):
    d = _diag("0", "stop", "0.0,0.0", "0.0,0.0")
    d.update({"_t": t, "cmd_gap_ms": repr(gap_ms), "deadline_misses": str(misses), "deadline_met": met,
              "control_period_s": "0.05", "step_ms_p99": "7.5", "stalls": "0" if stall is None else "1",
              "longest_cmd_gap_ms": repr(longest if longest is not None else gap_ms),
              "periods_without_cmd": str(periods)})
    if stall is not None:
        d["stall_s"] = repr(stall)
    return d


def test_a_stall_is_named_in_the_summary_with_its_time_and_length():
    """A 1.5 s freeze: 30 nominals never answered in time (the filter's count), one command ending it."""
    diags = [_timed(1.0, 50.0, 0), _timed(1.05, 50.0, 1, met="False"), {"status_code": "0", "deadline_misses": "1"},
             _timed(2.6, 1500.0, 31, stall=1.5, periods=29), _timed(2.65, 50.0, 31, longest=1500.0, periods=29)]
    from plcbf_ros.launch.report import deadline_summary

    t = deadline_summary(diags)
    assert t["deadline_misses"] == 31 and t["longest_cmd_gap_ms"] == 1500.0 and t["control_period_s"] == 0.05
    assert t["stalls"] == [{"t_s": 1.1, "length_s": 1.5}] and t["deadline_miss_times_s"] == [1.05]
    assert t["step_ms_p99_filter"] == 7.5
    text = "\n".join(summary_lines(dict(SUMMARY, nominals_dropped=30, **t)))
    assert t["periods_without_cmd"] == 29
    assert ("deadlines: period 50 ms, missed 31, periods without a command 29, longest gap between commands "
            "1500 ms, stalls 1") in text
    assert "STALL: no command for 1.50 s from episode time 1.10 s" in text
    assert "stall" not in "\n".join(summary_lines(SUMMARY)).lower()      # an older summary: no deadline line
    assert deadline_summary([_diag("0", "stop", "0,0")])["deadline_misses"] is None


def test_run_png_marks_stalls_and_late_answers(tmp_path, monkeypatch):
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    world = DoubleIntegratorWorld()
    diags = [_diag("0", "stop", "0.1,0.0", "0.0,0.0")] * 5
    plots.plot_run(tmp_path / "run.png", world, np.zeros((5, 4)), diags, clearance=[1.0] * 5,
                   stalls=[{"t_s": 0.05, "length_s": 0.1}], misses=[0.2])
    (fig,) = figs
    texts = _legend_texts(fig)
    assert "stall (1): no command" in texts and "late answer (1)" in texts
    bands = [p for ax in fig.axes for p in ax.patches if p.get_facecolor()[:3] == pytest.approx((0.5, 0.0, 0.5), abs=0.01)]
    assert len(bands) >= 4          # the stall on every time panel


def test_join_lines_name_the_domain_in_commands_that_can_be_pasted():
    from plcbf_ros.launch.report import join_lines

    lines = join_lines(42)
    assert lines[0].startswith("  ROS domain: 42, this host only")
    assert [ln.strip() for ln in lines[1:]] == [
        "ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST ros2 topic echo /cmd",
        "ROS_DOMAIN_ID=42 ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST plcbf-record -o my_run.mcap --all"]


def test_the_filter_is_told_the_simulators_command_timeout(tmp_path):
    """The stale-state prediction models the robot's timeout: the launcher passes the simulator's (the
    scenario's default, an explicit cmd_timeout, 0 when the simulator holds), unless the file sets one."""
    from plcbf_ros.launch.cli import simulator_cmd_timeout
    from plcbf_ros.nodes.simulator import CMD_TIMEOUTS, DEFAULT_CMD_TIMEOUT

    assert simulator_cmd_timeout("quadrotor") == CMD_TIMEOUTS["quadrotor"] == 0.15
    assert simulator_cmd_timeout("highway") == DEFAULT_CMD_TIMEOUT == 0.5
    assert simulator_cmd_timeout("quadrotor", {"cmd_timeout": 0.3}) == 0.3
    assert simulator_cmd_timeout("quadrotor", {"timeout_action": "hold"}) == 0.0
    params = tmp_path / "p.yaml"
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    config_dir: /x\n")
    assert filter_args(params, None, 0.15) == ["--params-file", str(params), "-p", "robot_cmd_timeout:=0.15"]
    params.write_text("/**/safety_filter:\n  ros__parameters:\n    config_dir: /x\n    robot_cmd_timeout: 0.0\n")
    assert filter_args(params, None, 0.15) == ["--params-file", str(params)]


def _zero_height(ax) -> float:
    lo, hi = ax.get_ylim()
    return -lo / (hi - lo)


@given(st.tuples(st.floats(-50, 50), st.floats(-50, 50)), st.tuples(st.floats(-50, 50), st.floats(-50, 50)))
@settings(max_examples=60, deadline=None)
def test_align_zeros_puts_zero_at_one_height_and_keeps_the_data(a, b):
    fig, left = plots.plt.subplots()
    right = left.twinx()
    left.set_ylim(min(a) - 1e-3, max(a) + 1e-3)
    right.set_ylim(min(b) - 1e-3, max(b) + 1e-3)
    before = [ax.get_ylim() for ax in (left, right)]
    plots.align_zeros(left, right)
    assert _zero_height(left) == pytest.approx(_zero_height(right), abs=1e-9)
    for ax, (lo, hi) in zip((left, right), before):       # widened, never narrowed, and 0 inside
        new_lo, new_hi = ax.get_ylim()
        assert new_lo <= min(lo, 0.0) + 1e-9 and new_hi >= max(hi, 0.0) - 1e-9 and new_lo < 0.0 < new_hi
    plots.plt.close(fig)


def _certificate_axes(fig, zoom=False):
    want = "zoom: certificate and true clearance" if zoom else "certificate and true clearance"
    (left,) = [ax for ax in fig.axes if ax.get_title() == want]
    (right,) = [ax for ax in fig.axes if ax is not left and ax.bbox.bounds == left.bbox.bounds]
    return left, right


def test_run_png_aligns_the_zeros_clips_a_far_clearance_and_marks_its_minimum(tmp_path, monkeypatch):
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    n = 200
    H = np.linspace(-0.5, 2.0, n)
    clearance = np.concatenate([np.linspace(70.0, 0.27, 120), np.linspace(0.27, 40.0, n - 120)])
    diags = [dict(_diag("0", "stop", "0.1,0.0" if 50 <= k < 60 else "0.0,0.0", "0.0,0.0", H=float(H[k]),
                        intervening=str(50 <= k < 60)), _t=k * 0.05) for k in range(n)]
    plots.plot_run(tmp_path / "run.png", DoubleIntegratorWorld(), np.zeros((n, 4)), diags, clearance=clearance,
                   input_box=(["ax", "ay"], np.array([-0.5, -0.5]), np.array([0.5, 0.5])))
    (fig,) = figs
    for zoom in (False, True):
        left, right = _certificate_axes(fig, zoom)
        assert _zero_height(left) == pytest.approx(_zero_height(right), abs=1e-9)
        assert right.get_ylim()[1] <= plots.CLEARANCE_AXIS_M + 1e-9
    left, right = _certificate_axes(fig)
    assert right.get_ylim()[1] == pytest.approx(plots.CLEARANCE_AXIS_M) and "clipped at 5 m" in right.get_ylabel()
    (low,) = [ln for ln in right.lines if ln.get_label().startswith("min clearance")]
    assert low.get_label() == "min clearance 0.27 m at t = 5.95 s" and list(low.get_ydata()) == [pytest.approx(0.27)]
    assert "min clearance 0.27 m at t = 5.95 s" in _legend_texts(fig)


def test_run_png_marks_each_fallback_by_its_reason(tmp_path, monkeypatch):
    from plcbf_ros.core.status import Status

    codes = {3: "1", 4: "1", 5: "1", 9: "2", 10: "2"}
    diags = [dict(_diag(codes.get(k, "0"), "stop", "0.0,0.0", "0.0,0.0", H=-0.2 if k in codes else 1.0,
                        intervening="False"), _t=k * 0.05) for k in range(20)]
    fig = _figure(tmp_path, monkeypatch, diags)
    left, _ = _certificate_axes(fig)
    marks = {ln.get_label(): ln for ln in left.lines if ln.get_label().startswith("status ")}
    no_safe, qp = "status 1: fallback: no safe policy (3)", "status 2: fallback: QP infeasible (2)"
    assert Status(1).reason == "fallback: no safe policy" and Status(2).reason == "fallback: QP infeasible"
    assert set(marks) == {no_safe, qp}
    np.testing.assert_allclose(marks[no_safe].get_xdata(), [0.15, 0.2, 0.25])
    np.testing.assert_allclose(marks[qp].get_ydata(), [-0.2, -0.2])
    assert set(marks) <= _legend_texts(fig)


def test_more_than_16_policies_are_grouped_by_family():
    names = [f"heading_{k}" for k in range(64)] + ["nominal", "slow_3", "slow_12"]
    y, ticks, labels = plots.policy_rows(["heading_0", "heading_63", "heading_9", "heading_10", "nominal", "slow_12",
                                          "slow_3"] + names)
    assert labels == ["heading (64)", "nominal (1)", "slow (2)"] and ticks == [0, 1, 2]
    # members spread over [-0.35, 0.35] around their family's row in numeric order (9 before 10)
    assert y[:7] == pytest.approx([-0.35, 0.35, -0.35 + 0.7 * 9 / 63, -0.35 + 0.7 * 10 / 63, 1.0, 2.35, 1.65])
    y, ticks, labels = plots.policy_rows(["stop", "up", "stop"])     # few policies: a row each, by name
    assert labels == ["stop", "up"] and list(y) == [0.0, 1.0, 0.0]


def test_run_png_marks_the_simulators_minimum_when_the_recorder_missed_the_last_states(tmp_path, monkeypatch):
    """A collision two steps after the last state the recorder got: the summary's -0.19 m, not the recorded
    states' 1.1 m, is the minimum marked (at the run's last step)."""
    figs = []
    monkeypatch.setattr(plots.plt, "close", figs.append)
    diags = [dict(_diag("0", "stop", "0.0,0.0", "0.0,0.0", intervening="False"), _t=k * 0.05) for k in range(20)]
    clearance = list(np.linspace(3.0, 1.1, 20))
    plots.plot_run(tmp_path / "run.png", DoubleIntegratorWorld(), np.zeros((20, 4)), diags, clearance=clearance,
                   steps=22, min_clearance=-0.19)
    (fig,) = figs
    _, right = _certificate_axes(fig)
    (low,) = [ln for ln in right.lines if ln.get_label().startswith("min clearance")]
    assert low.get_label().startswith("min clearance -0.19 m at the end (t = 1.10 s; simulator")
    assert list(low.get_ydata()) == [pytest.approx(-0.19)] and right.get_ylim()[0] < -0.19
    figs.clear()
    plots.plot_run(tmp_path / "run.png", DoubleIntegratorWorld(), np.zeros((20, 4)), diags, clearance=clearance,
                   steps=19, min_clearance=1.1)        # the recorded minimum is the run's: marked where it was
    (fig,) = figs
    _, right = _certificate_axes(fig)
    (low,) = [ln for ln in right.lines if ln.get_label().startswith("min clearance")]
    assert low.get_label() == "min clearance 1.10 m at t = 0.95 s"
