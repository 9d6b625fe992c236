"""Test-suite setup: float64 JAX before anything imports the library's jitted code.

``jax_numpy_rank_promotion='raise'`` is deliberately NOT enabled: the library relies on implicit
rank promotion (e.g. ``plcbf_ros/core/volume.py`` ``c = a * w`` with a (P, m) and w (m,), and
``plcbf_ros/core/qp.py`` ``jnp.clip(u_nom[None, :] + ..., lo, hi)`` with (2m+1, m) vs (m,)), so
raising would break every filter step.

Missing ROS packages (rclpy, the message packages, rosbags, mcap_ros2) stop the session with one message
saying what to install, unless ``PLCBF_TESTS_WITHOUT_ROS=1`` is set (test/required_packages.py).
"""
from plcbf_ros.precision import enable_x64

enable_x64()

from pathlib import Path  # noqa: E402

import pytest  # noqa: E402

import required_packages  # noqa: E402

REPO = Path(__file__).resolve().parents[1]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"


MISSING_ROS = pytest.StashKey[dict]()


def pytest_configure(config):
    config.stash[MISSING_ROS] = required_packages.check(config)


def pytest_report_header(config):
    missing = config.stash.get(MISSING_ROS, {})
    if missing:
        return (f"{required_packages.OPT_OUT}=1: not installed: {', '.join(sorted(missing))}; "
                "the tests that import them are skipped")
    return None


def pytest_terminal_summary(terminalreporter, config):
    missing = config.stash.get(MISSING_ROS, {})
    if missing:
        terminalreporter.write_line(f"{required_packages.OPT_OUT}=1: tests importing {', '.join(sorted(missing))} "
                                    "were skipped (not installed)", yellow=True)


@pytest.fixture(scope="session")
def di_config_path():
    return DI_CONFIG


@pytest.fixture(scope="session")
def di_filter():
    """The shipped double-integrator filter (closed-form QP) in the continuous-time formulation of
    eq. 11 (cbf_condition 'continuous') with the full gradient (gradient 'forward'), so tests can
    check grad_H and eq. 11-12 against it; compiled once per session. The 'lie' mode is checked
    against it in test_filter.py, the shipped 'sampled' condition in test_rollout.py.

    Tests that change ``params`` must restore them (use the ``restore_params`` fixture).
    """
    from plcbf_ros.core.config import load_filter

    return load_filter(DI_CONFIG, overrides={"gradient": "forward", "cbf_condition": "continuous"})


@pytest.fixture(scope="session")
def di_shipped():
    """The double-integrator filter exactly as config/double_integrator.yaml ships it (what the
    node runs: cbf_condition 'sampled', gradient 'lie')."""
    from plcbf_ros.core.config import load_filter

    return load_filter(DI_CONFIG)


@pytest.fixture
def restore_params(di_filter):
    saved = di_filter.params
    yield di_filter
    di_filter.params = saved
