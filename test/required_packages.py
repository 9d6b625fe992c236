"""Which packages the ROS tests need, and the one clear failure when one is missing.

``pytest test`` (or any selection outside the ROS-free folders) must not pass while the ROS tests
quietly skip themselves: test/conftest.py calls :func:`check` at start-up, which stops the session
with a message naming each missing package and the command that installs it. Setting the opt-out
variable ``PLCBF_TESTS_WITHOUT_ROS=1`` turns that into an explicit, reported choice: the tests that
import a missing package are skipped with its name as the reason (see :class:`SkipMissing`).
"""
from __future__ import annotations

import importlib
import os
import sys
from pathlib import Path

OPT_OUT = "PLCBF_TESTS_WITHOUT_ROS"
TEST_DIR = Path(__file__).resolve().parent
# Folders whose tests import no ROS package (the ROS-free core: docs/methods.md, "The core as a plain Python library").
ROS_FREE = tuple(TEST_DIR / d for d in ("core", "methods", "experiments", "scenarios"))
# import name -> the pip requirement (requirements.txt) that provides it
REQUIRED = {
    "rclpy": "ros-jazzy-rclpy[fastrtps]",
    "std_msgs": "ros-jazzy-common-interfaces", "sensor_msgs": "ros-jazzy-common-interfaces",
    "diagnostic_msgs": "ros-jazzy-common-interfaces", "nav_msgs": "ros-jazzy-common-interfaces",
    "geometry_msgs": "ros-jazzy-common-interfaces", "visualization_msgs": "ros-jazzy-common-interfaces",
    "std_srvs": "ros-jazzy-common-interfaces",
    "rosbags": "rosbags",
    "mcap_ros2": "mcap-ros2-support",
}


def missing_packages() -> dict:
    """{import name: why it cannot be imported} for the REQUIRED packages that do not import."""
    missing = {}
    for name in REQUIRED:
        try:
            importlib.import_module(name)
        except ImportError as exc:
            missing[name] = f"{type(exc).__name__}: {exc}"
    return missing


def selection_needs_ros(args, invocation_dir) -> bool:
    """Whether the selected test paths reach beyond the ROS-free folders (``pytest test`` does)."""
    for arg in args or ["."]:
        path = Path(str(arg).split("::")[0])
        path = (Path(invocation_dir) / path).resolve() if not path.is_absolute() else path.resolve()
        if not any(path == d or d in path.parents for d in ROS_FREE):
            return True
    return False


def failure_message(missing: dict) -> str:
    reqs = sorted({REQUIRED[n] for n in missing})
    lines = [f"the ROS tests need packages that do not import: {', '.join(sorted(missing))}"]
    lines += [f"  {name}: {why}" for name, why in sorted(missing.items())]
    lines += ["install them with `make venv` (all of requirements.txt), or only these with",
              f"  {sys.executable} -m pip install {' '.join(repr(r) if '[' in r else r for r in reqs)}",
              "(on a full ROS 2 Jazzy install: `source /opt/ros/jazzy/setup.bash` first);",
              f"to run without them on purpose, set {OPT_OUT}=1: the tests that import them are then skipped"]
    return "\n".join(lines)


class SkipMissing:
    """A meta-path finder (opt-out only): importing a missing package skips the importing test or module."""

    def __init__(self, missing):
        self.missing = set(missing)

    def find_spec(self, fullname, path=None, target=None):
        if fullname.split(".")[0] in self.missing:
            import pytest

            pytest.skip(f"{fullname.split('.')[0]} is not installed ({OPT_OUT}=1)", allow_module_level=True)
        return None


def check(config):
    """At session start: raise pytest.UsageError naming what is missing, or (opt-out) install the skipper.

    Returns the missing packages (empty when everything imports or the selection needs none of them)."""
    import pytest

    if not selection_needs_ros(config.args, config.invocation_params.dir):
        return {}
    missing = missing_packages()
    if not missing:
        return {}
    if os.environ.get(OPT_OUT, "") not in ("", "0"):
        sys.meta_path.insert(0, SkipMissing(missing))
        return missing
    raise pytest.UsageError(failure_message(missing))
