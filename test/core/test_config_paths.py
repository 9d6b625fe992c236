"""Where config files are found (config.resolve_path): the shipped configs by the names the README uses
(``config/<name>.yaml``) from any working directory, from the checkout or from an install's
share/plcbf_ros/config, and a library_file that is not found names the way to point the node at it.
ROS-free: the filters are built, not run.
"""
import shutil
import sys
from pathlib import Path

import numpy as np
import pytest

from plcbf_ros import config
from plcbf_ros.config import ConfigError, build_filter, load_filter, resolve_path

REPO = Path(__file__).resolve().parents[2]
SHIPPED = REPO / "config"


def _same_filter(a, b):
    assert list(a.policy_names) == list(b.policy_names)
    assert (a.spec.horizon_steps, a.spec.dt) == (b.spec.horizon_steps, b.spec.dt)
    import jax

    for x, y in zip(jax.tree_util.tree_leaves(a.params), jax.tree_util.tree_leaves(b.params)):
        np.testing.assert_array_equal(np.asarray(x), np.asarray(y))


def test_a_shipped_config_by_its_readme_name_loads_from_any_working_directory(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)                       # neither the checkout nor its config/
    assert resolve_path("config/double_integrator.yaml", key="config") == SHIPPED / "double_integrator.yaml"
    _same_filter(load_filter("config/double_integrator.yaml"), load_filter(SHIPPED / "double_integrator.yaml"))


def test_shipped_configs_resolve_from_an_install_share_folder(tmp_path, monkeypatch):
    """As pip or colcon installs them (setup.py data_files: <prefix>/share/plcbf_ros/config), no checkout."""
    prefix = tmp_path / "prefix"
    share = prefix / "share" / "plcbf_ros" / "config"
    share.mkdir(parents=True)
    for name in ("double_integrator.yaml", "double_integrator_library.yaml"):
        shutil.copy(SHIPPED / name, share / name)
    monkeypatch.setattr(config, "CHECKOUT_CONFIG", tmp_path / "no_checkout" / "config")
    monkeypatch.setattr(sys, "prefix", str(prefix))
    monkeypatch.setenv("AMENT_PREFIX_PATH", str(tmp_path / "no_ament"))
    monkeypatch.chdir(tmp_path)
    assert resolve_path("config/double_integrator.yaml", key="config") == share / "double_integrator.yaml"
    assert resolve_path("double_integrator.yaml", key="config") == share / "double_integrator.yaml"
    filt = load_filter("config/double_integrator.yaml")
    assert list(filt.policy_names) == list(load_filter(SHIPPED / "double_integrator.yaml").policy_names)


def test_a_missing_library_file_suggests_config_dir(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    cfg = config.node_parameters(config.load_yaml(SHIPPED / "double_integrator.yaml"), "safety_filter")
    cfg = dict(cfg, library_file="my_own_library.yaml")
    with pytest.raises(ConfigError) as err:
        build_filter(cfg, extra_keys=config.NODE_ONLY_KEYS)
    msg = str(err.value)
    assert msg.startswith("library_file: file 'my_own_library.yaml' not found (looked in [")
    assert "-p config_dir:=" in msg


def test_a_missing_config_is_still_a_config_error(tmp_path, monkeypatch):
    monkeypatch.chdir(tmp_path)
    with pytest.raises(ConfigError, match="config: file 'config/no_such_robot.yaml' not found"):
        load_filter("config/no_such_robot.yaml")
