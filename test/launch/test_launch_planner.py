"""plcbf-launch with the user's planner: the README's copy-paste planner (``my_planner.py``) run by
``--planner CMD``, and ``--no-planner`` with that planner started beside the launcher in its domain.

The README says of its planner: alone it drives through the obstacle disk at the origin, through the
filter it passes it. The first half is checked here from the README's own gains with the double
integrator's equations in NumPy; the second over ROS, with the README's code as it is printed there.
"""
import os
import re
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

REPO = Path(__file__).resolve().parents[2]
DURATION = 8.0       # simulated s: the nominal reaches the obstacle at ~5.6 s


def readme_planner() -> str:
    text = (REPO / "README.md").read_text()
    m = re.search(r"```python\n(# my_planner\.py\n.*?)```", text, re.S)
    assert m, "README.md: the my_planner.py block is gone"
    return m.group(1)


def test_the_readme_planner_alone_drives_through_the_obstacle():
    ns = {"__name__": "my_planner"}
    exec(compile(readme_planner(), "my_planner.py", "exec"), ns)
    goal, kp, kd, a_max = ns["GOAL"], ns["KP"], ns["KD"], ns["A_MAX"]
    # the double integrator from (-8, 0) at rest, the obstacle disk at the origin: 1.0 m + the robot's 0.5 m
    p, v, dt, clearance = np.array([-8.0, 0.0]), np.zeros(2), 0.05, []
    for _ in range(int(DURATION / dt)):
        u = np.clip(kp * (goal - p) - kd * v, -a_max, a_max)
        p, v = p + v * dt + 0.5 * u * dt ** 2, v + u * dt
        clearance.append(np.linalg.norm(p) - 1.5)
    assert min(clearance) < -0.5


def _planner_file(tmp_path: Path) -> Path:
    path = tmp_path / "my_planner.py"
    path.write_text(readme_planner())
    return path


def _check_filtered_run(summary, out: Path):
    logs = "\n".join(f"--- {p.name}\n{p.read_text()[-1500:]}" for p in sorted(out.glob("*.log")))
    assert summary["failure"] is None, logs
    assert summary["collided"] is False and summary["min_clearance_m"] > 0.0, summary
    # the filter answered the user's planner and changed some of its commands (how many answers arrive per
    # simulated step depends on the machine's load: the simulator holds the last command, as a robot does)
    assert summary["commands"] >= 20 and summary["interventions"] > 0, summary


def test_plcbf_launch_runs_the_users_planner(tmp_path, launch_domain_id):
    from plcbf_ros.launch.cli import run

    out = tmp_path / "run"
    planner = [sys.executable, str(_planner_file(tmp_path))]
    with pytest.MonkeyPatch.context() as mp:        # run() exports the domain to this process: restore it
        summary = run("double_integrator", out, DURATION, rate_factor=2.0, domain_id=launch_domain_id, quiet=True,
                      planner=planner)
        mp.undo()
    _check_filtered_run(summary, out)
    assert summary["planner"] == f"{sys.executable} {out.parent / 'my_planner.py'}"
    assert "planner" in summary["pids"] and "nominal_planner" not in summary["pids"]
    assert summary["exit_codes"]["planner"] == 0               # stopped by SIGINT, which its main() handles
    assert "filtered cmd" in (out / "planner.log").read_text()   # it read the filter's answers back


def test_a_planner_that_does_not_exist_is_refused_before_anything_starts(tmp_path, capsys):
    from plcbf_ros.launch.cli import main, run

    with pytest.raises(SystemExit) as exc:
        main(["double_integrator", "--out", str(tmp_path / "run"), "--planner", "no-such-planner-program --flag"])
    assert exc.value.code == 2
    assert "--planner: no such program: no-such-planner-program" in capsys.readouterr().err
    with pytest.raises(SystemExit):
        main(["double_integrator", "--planner", "python3 x.py", "--no-planner"])     # one or the other
    with pytest.raises(ValueError, match="no such program"):
        run("double_integrator", tmp_path / "run", DURATION, planner=["no-such-planner-program"])
    assert not (tmp_path / "run").exists()


def test_no_planner_waits_for_the_users_planner_in_the_printed_domain(tmp_path, launch_domain_id):
    out = tmp_path / "run"
    launcher = subprocess.Popen([sys.executable, "-m", "plcbf_ros.launch.cli", "double_integrator", "--duration",
                                 str(DURATION), "--rate-factor", "2", "--out", str(out), "--domain-id",
                                 str(launch_domain_id), "--no-planner"], cwd=REPO, stdout=subprocess.PIPE,
                                stderr=subprocess.STDOUT, text=True)
    user = None
    seen = []
    try:
        deadline = time.monotonic() + 120.0
        for line in launcher.stdout:
            seen.append(line)
            if "no planner started" in line:
                break
            assert time.monotonic() < deadline, "".join(seen)
        assert f"ROS domain {launch_domain_id}" in seen[-1], "".join(seen)
        env = dict(os.environ, ROS_DOMAIN_ID=str(launch_domain_id), ROS_AUTOMATIC_DISCOVERY_RANGE="LOCALHOST")
        user = subprocess.Popen([sys.executable, str(_planner_file(tmp_path))], env=env, stdout=subprocess.DEVNULL,
                                stderr=subprocess.DEVNULL)
        rest, _ = launcher.communicate(timeout=120)
        seen.append(rest)
    finally:
        for p in (launcher, user):
            if p is not None and p.poll() is None:
                p.kill()
                p.wait()
    import json

    summary = json.loads((out / "summary.json").read_text())
    assert launcher.returncode == 0, "".join(seen)
    assert summary["planner"] == "none" and set(summary["pids"]) == {"safety_filter", "simulator"}
    assert "simulator + none + safety_filter" in seen[0]
    _check_filtered_run(summary, out)
