"""launch/safety_filter.launch.py (for ``ros2 launch`` in a Jazzy workspace; no launch wheels exist on PyPI).

It is loaded with small stand-ins for ``launch`` and ``launch_ros`` that record what it builds; every
executable, parameter file and topic it names is then checked against the package: the executable
against setup.py's console scripts (installed to lib/plcbf_ros, where ``ros2 run`` and launch_ros look),
the default params file against config/, each remapping's source against the node's topic parameters,
and the launch file itself against what setup.py installs to share/.
"""
import importlib.util
import sys
import types
from pathlib import Path

import pytest

REPO = Path(__file__).resolve().parents[2]
LAUNCH_FILE = REPO / "launch" / "safety_filter.launch.py"


class _Recorded:
    """A stand-in for one launch class: remembers its constructor arguments."""

    def __init__(self, *args, **kwargs):
        self.args, self.kwargs = args, kwargs


def _stand_ins() -> dict:
    mods = {}
    for name, classes in {"launch": ["LaunchDescription"], "launch.actions": ["DeclareLaunchArgument"],
                          "launch.substitutions": ["LaunchConfiguration", "PathJoinSubstitution"],
                          "launch_ros": [], "launch_ros.actions": ["Node"],
                          "launch_ros.substitutions": ["FindPackageShare"]}.items():
        m = types.ModuleType(name)
        for c in classes:
            setattr(m, c, type(c, (_Recorded,), {}))
        mods[name] = m
    return mods


@pytest.fixture
def description(monkeypatch):
    for name, mod in _stand_ins().items():
        monkeypatch.setitem(sys.modules, name, mod)
    spec = importlib.util.spec_from_file_location("safety_filter_launch", LAUNCH_FILE)
    module = importlib.util.module_from_spec(spec)
    spec.loader.exec_module(module)
    return module.generate_launch_description()


def _resolve(value, arguments: dict):
    """A recorded substitution as text: LaunchConfiguration -> its argument's default; paths joined."""
    kind = type(value).__name__
    if kind == "LaunchConfiguration":
        return _resolve(arguments[value.args[0]], arguments)
    if kind == "PathJoinSubstitution":
        return "/".join(_resolve(v, arguments) for v in value.args[0])
    if kind == "FindPackageShare":
        assert value.args[0] == "plcbf_ros"
        return str(REPO)                        # the package share holds what the repository's root holds
    return value


def _setup_installs(monkeypatch):
    """setup.py's console script names and its data_files {dest: [files]}, from setup.py run with a
    setuptools.setup that only records its arguments."""
    import runpy

    import setuptools

    seen = {}
    monkeypatch.setattr(setuptools, "setup", lambda **kw: seen.update(kw))
    monkeypatch.chdir(REPO)                      # its globs are relative to the package root
    runpy.run_path(str(REPO / "setup.py"), run_name="__main__")
    scripts = [e.split("=")[0].strip() for e in seen["entry_points"]["console_scripts"]]
    return scripts, {dest: sorted(files) for dest, files in seen["data_files"]}


def test_the_launch_file_names_what_the_package_installs(description, monkeypatch):
    from plcbf_ros import parameters

    actions = description.args[0]
    arguments = {a.args[0]: a.kwargs["default_value"] for a in actions if type(a).__name__ == "DeclareLaunchArgument"}
    (node,) = [a for a in actions if type(a).__name__ == "Node"]
    scripts, data = _setup_installs(monkeypatch)
    assert node.kwargs["package"] == "plcbf_ros" and node.kwargs["executable"] in scripts
    assert node.kwargs["name"] == "safety_filter"
    params = [_resolve(p, arguments) for p in node.kwargs["parameters"]]
    assert params == [str(REPO / "config" / "double_integrator.yaml")] and Path(params[0]).is_file()
    # every topic the node subscribes or publishes by parameter is remappable, each by its default name
    topics = {parameters.SCHEMA[k].default for k in parameters.SCHEMA if k.endswith("_topic")}
    sources = {src for src, _ in node.kwargs["remappings"]}
    assert sources == topics
    assert all(_resolve(dst, arguments) == src for src, dst in node.kwargs["remappings"])
    # the launch file and the configs go to the package share
    assert "launch/safety_filter.launch.py" in data["share/plcbf_ros/launch"]
    assert "config/double_integrator.yaml" in data["share/plcbf_ros/config"]


def test_a_remapping_argument_changes_only_its_topic(description):
    actions = description.args[0]
    arguments = {a.args[0]: a.kwargs["default_value"] for a in actions if type(a).__name__ == "DeclareLaunchArgument"}
    (node,) = [a for a in actions if type(a).__name__ == "Node"]
    arguments["nominal_cmd"] = "/planner/cmd"                # ros2 launch ... nominal_cmd:=/planner/cmd
    remapped = {src: _resolve(dst, arguments) for src, dst in node.kwargs["remappings"]}
    assert remapped.pop("nominal_cmd") == "/planner/cmd"
    assert all(src == dst for src, dst in remapped.items())
