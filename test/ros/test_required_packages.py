"""Without rclpy (or rosbags, mcap_ros2) the suite fails at once with what to install; it never passes
by skipping the ROS tests, unless PLCBF_TESTS_WITHOUT_ROS=1 says so (test/required_packages.py).

The missing packages are simulated: pytest runs in a subprocess with test/hide_packages_plugin.py,
which makes installed packages fail to import, loaded with ``-p`` before any conftest.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

import required_packages

REPO = Path(__file__).resolve().parents[2]
USAGE_ERROR = int(pytest.ExitCode.USAGE_ERROR)


def _pytest(hidden, *args, opt_out=False):
    env = {k: v for k, v in os.environ.items() if k != required_packages.OPT_OUT}
    env.update(PLCBF_HIDE_PACKAGES=",".join(hidden),
               PYTHONPATH=os.pathsep.join([str(REPO / "test")] + [p for p in [env.get("PYTHONPATH")] if p]))
    if opt_out:
        env[required_packages.OPT_OUT] = "1"
    proc = subprocess.run([sys.executable, "-m", "pytest", "-q", "-rs", "-p", "no:cacheprovider",
                           "-p", "hide_packages_plugin", *args], cwd=REPO, env=env, capture_output=True, text=True,
                          timeout=300)
    return proc.returncode, proc.stdout + proc.stderr


def test_missing_rclpy_fails_the_session_naming_it_and_the_install_command():
    code, out = _pytest(["rclpy"], "--collect-only", "test/nodes/test_lean_spin.py")
    assert code == USAGE_ERROR, out
    assert "need packages that do not import: rclpy" in out, out
    assert "pip install 'ros-jazzy-rclpy[fastrtps]'" in out and "make venv" in out, out
    assert f"{required_packages.OPT_OUT}=1" in out
    assert "tests collected" not in out and "SKIPPED" not in out, out      # nothing ran, nothing skipped


def test_missing_bag_readers_are_named_with_their_pip_packages():
    code, out = _pytest(["rosbags", "mcap_ros2"], "--collect-only", "test/ros/test_bag_readers.py")
    assert code == USAGE_ERROR, out
    assert "need packages that do not import: mcap_ros2, rosbags" in out, out
    assert "pip install mcap-ros2-support rosbags" in out, out
    assert "rclpy" not in out.split("install them")[0], out          # rclpy itself imports


def test_opt_out_skips_what_imports_the_missing_package_and_says_so():
    code, out = _pytest(["rclpy"], "--collect-only", "test/nodes/test_lean_spin.py", "test/runtime/test_runtime_modes.py",
                        opt_out=True)
    assert code == 0, out
    assert "rclpy is not installed (PLCBF_TESTS_WITHOUT_ROS=1)" in out, out     # the lean loop's module
    assert "5 tests collected" in out and "test_runtime_modes.py::" in out, out  # the ROS-free runtime tests
    assert "test_lean_spin.py::" not in out
    assert "tests importing rclpy were skipped (not installed)" in out, out


@pytest.mark.parametrize("args, needed", [
    (["test/core"], False), (["test/core/test_qp.py::test_closed_form_kkt_multiplier"], False),
    (["test/methods", "test/scenarios/test_mpcc.py"], False),
    (["test"], True), ([], True), (["test/runtime/test_runtime.py"], True), (["test/bench"], True),
    (["test/core", "test/nodes/test_lean_spin.py"], True),
])
def test_only_a_selection_beyond_the_ros_free_folders_needs_ros(args, needed):
    assert required_packages.selection_needs_ros(args, REPO) is needed
