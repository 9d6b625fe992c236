"""safety_filter start-up: file parameters resolved from config_dir, and a start-up error reported once.

The error test runs the node as its own process (what a user sees on the terminal); the config_dir
test builds the node in-process from a params file kept in a temporary folder beside its library,
with the working directory somewhere else.
"""
import os
import subprocess
import sys
from pathlib import Path

import pytest

from rclpy.parameter import Parameter  # noqa: E402

from plcbf_ros.nodes.common import StartupError, overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"
# A library of our own (two of the shipped four policies, other names), so that the node's policy
# names show which file it read.
MY_LIBRARY = """policies:
  - name: brake
    type: stop
    params: {v_eps: 0.1}
  - name: climb
    type: constant_input
    params: {u: [0.0, 0.5]}
"""


@pytest.fixture
def cfg_folder(tmp_path, monkeypatch):
    cfg = tmp_path / "cfg"
    cfg.mkdir()
    (cfg / "my_lib.yaml").write_text(MY_LIBRARY)
    text = DI_CONFIG.read_text().replace("library_file: double_integrator_library.yaml", "library_file: my_lib.yaml")
    assert "my_lib.yaml" in text
    (cfg / "params.yaml").write_text(text)
    elsewhere = tmp_path / "elsewhere"
    elsewhere.mkdir()
    monkeypatch.chdir(elsewhere)            # not the params file's folder, not the repository
    return cfg


def _node(ctx, params_file, **extra):
    overrides = overrides_from_file(params_file, "safety_filter") + [Parameter(k, value=v) for k, v in extra.items()]
    return SafetyFilterNode(parameter_overrides=overrides, context=ctx, namespace="config_dir_test")


def test_library_file_resolved_from_config_dir(ctx, cfg_folder):
    node = _node(ctx, cfg_folder / "params.yaml", config_dir=str(cfg_folder))
    try:
        assert list(node.filter.policy_names) == ["brake", "climb"]
    finally:
        node.destroy_node()


def test_without_config_dir_the_library_beside_the_params_file_is_not_found(ctx, cfg_folder):
    with pytest.raises(StartupError, match=r"library_file: file 'my_lib.yaml' not found"):
        _node(ctx, cfg_folder / "params.yaml")


def test_config_dir_must_be_a_folder(ctx, cfg_folder):
    with pytest.raises(StartupError, match="config_dir: must be an existing folder"):
        _node(ctx, cfg_folder / "params.yaml", config_dir=str(cfg_folder / "no_such_folder"))


def test_startup_error_printed_once_with_the_nearest_name(tmp_path, ros_isolation):
    bad = tmp_path / "bad.yaml"
    text = DI_CONFIG.read_text().replace("    max_obstacles: 8\n", "    max_obstacles: 8\n    nominal_timout: 0.5\n")
    assert "nominal_timout" in text
    bad.write_text(text)
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.run([sys.executable, "-m", "plcbf_ros.nodes.safety_filter", "--ros-args", "--params-file",
                           str(bad)], cwd=REPO, env=env, capture_output=True, text=True, timeout=120)
    out = proc.stdout + proc.stderr
    assert proc.returncode == 2, out
    assert out.count("nominal_timout: unknown parameter") == 1, out
    assert "did you mean 'nominal_timeout'?" in out
    assert "'nominal_timeout'" in out.split("node parameters:")[1], out     # the node's own keys are listed
    assert "Traceback" not in out


@pytest.mark.parametrize("setting, message", [
    ("alpha:=-1.0", "alpha: must be > 0"),                          # a filter parameter
    ("status_period:=0.0", "status_period: must be > 0"),           # a node parameter
])
def test_invalid_parameter_value_makes_main_return_2(ros_isolation, capfd, monkeypatch, setting, message):
    """``safety_filter`` (nodes/safety_filter.py ``main``) on an invalid value: one line on stderr, exit code 2."""
    import jax

    from plcbf_ros.nodes import safety_filter

    # main() configures this process's XLA runtime (XLA_FLAGS if unset, synchronous dispatch): undone after
    monkeypatch.setenv("XLA_FLAGS", os.environ.get("XLA_FLAGS", ""))
    dispatch = jax.config.read("jax_cpu_enable_async_dispatch")
    try:
        code = safety_filter.main(["--ros-args", "--params-file", str(DI_CONFIG), "-p", setting,
                                   "-r", "__ns:=/exit_code_test"])
    finally:
        jax.config.update("jax_cpu_enable_async_dispatch", dispatch)
    err = capfd.readouterr().err
    assert code == 2, err
    assert f"[safety_filter] startup failed: {message}" in err and err.count("startup failed") == 1, err


def test_a_missing_params_file_is_one_line_and_exit_2(tmp_path, ros_isolation):
    missing = tmp_path / "no_such_params.yaml"
    proc = subprocess.run([sys.executable, "-m", "plcbf_ros.nodes.safety_filter", "--ros-args", "--params-file",
                           str(missing)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    assert proc.stderr == f"[safety_filter] startup failed: --params-file {missing}: no such file\n", proc.stderr


def test_a_params_file_rcl_cannot_parse_is_reported_without_a_traceback(tmp_path, ros_isolation):
    bad = tmp_path / "bad.yaml"
    bad.write_text("a: [\n")
    proc = subprocess.run([sys.executable, "-m", "plcbf_ros.nodes.safety_filter", "--ros-args", "--params-file",
                           str(bad)], cwd=REPO, capture_output=True, text=True, timeout=120)
    assert proc.returncode == 2, proc.stderr
    ours = [ln for ln in proc.stderr.splitlines() if ln.startswith("[safety_filter] startup failed: ")]
    assert len(ours) == 1 and "Couldn't parse params file" in ours[0], proc.stderr
    assert "Traceback" not in proc.stderr
