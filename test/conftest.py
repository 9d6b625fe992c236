"""Test-suite setup: float64 JAX before anything imports the library's jitted code.

``jax_numpy_rank_promotion='raise'`` is deliberately NOT enabled: the library relies on implicit
rank promotion (e.g. ``plcbf_ros/core/volume.py`` ``c = a * w`` with a (P, m) and w (m,), and
``plcbf_ros/core/qp.py`` ``jnp.clip(u_nom[None, :] + ..., lo, hi)`` with (2m+1, m) vs (m,)), so
raising would break every filter step.

Missing ROS packages (rclpy, the message packages, rosbags, mcap_ros2) stop the session with one message
saying what to install, unless ``PLCBF_TESTS_WITHOUT_ROS=1`` is set (test/required_packages.py).
"""
import os
from pathlib import Path

# One persistent XLA compilation cache for the session and every process it starts (nodes, launchers,
# Ray workers inherit the environment): the same filter compiled again (another fixture, another node
# start) is read back instead of compiled (~30 s for the quadrotor step). Inside the checkout, so a
# clean clone starts empty; the tracing still runs each time.
os.environ.setdefault("JAX_COMPILATION_CACHE_DIR", str(Path(__file__).resolve().parents[1] / ".jax_cache"))
os.environ.setdefault("JAX_PERSISTENT_CACHE_MIN_COMPILE_TIME_SECS", "0.5")

from plcbf_ros.precision import CPU_XLA_FLAGS, enable_x64  # noqa: E402

# The nodes, launchers, evaluation workers and replay CLIs run with configure_cpu_runtime's XLA_FLAGS, and
# the flags are part of the compilation cache's key: with the same flags here (set before the backend
# starts), a step compiled by a test is read back by the node that runs it, and the other way round. The
# in-process CLI tests (whose main() calls configure_cpu_runtime) no longer change the key halfway through.
os.environ.setdefault("XLA_FLAGS", CPU_XLA_FLAGS)
enable_x64()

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
    from plcbf_ros.config import load_filter

    return load_filter(DI_CONFIG, overrides={"gradient": "forward", "cbf_condition": "continuous"})


@pytest.fixture(scope="session")
def di_shipped():
    """The double-integrator filter exactly as config/double_integrator.yaml ships it (what the
    node runs: cbf_condition 'sampled', gradient 'lie')."""
    from plcbf_ros.config import load_filter

    return load_filter(DI_CONFIG)


@pytest.fixture
def restore_params(di_filter):
    saved = di_filter.params
    yield di_filter
    di_filter.params = saved


# ROS isolation for the in-process and multi-process ROS tests: every test process talks DDS only on
# localhost and on its own domains, so parallel runs of the suite (or other users on the machine) never see
# each other's topics. The variables are set before any ``rclpy.init``. Four kinds of domain (in-process
# nodes, the launcher tests, the quadrotor launcher test, the node fuzzer) sit 50 apart; under pytest-xdist
# the run is named by its controller (PYTEST_XDIST_TESTRUNUID, shared by the workers) and worker gw<i> takes
# offset i, so no two workers of one run share a domain (up to 50 workers); without xdist the pid names the run.
DOMAIN_KINDS = ("in_process", "launch", "quadrotor_launch", "fuzz")


def _domain_ids():
    worker = os.environ.get("PYTEST_XDIST_WORKER", "")
    if worker.startswith("gw"):
        run, index = int(os.environ.get("PYTEST_XDIST_TESTRUNUID", "0") or "0", 16), int(worker[2:])
    else:
        run, index = os.getpid(), 0
    assert index < 50, f"at most 50 xdist workers keep their ROS domains apart (got {worker})"
    return {kind: 1 + (run + 50 * k + index) % 200 for k, kind in enumerate(DOMAIN_KINDS)}


DOMAIN_IDS = _domain_ids()
IN_PROCESS_DOMAIN_ID = DOMAIN_IDS["in_process"]
LAUNCH_DOMAIN_ID = DOMAIN_IDS["launch"]
QUADROTOR_LAUNCH_DOMAIN_ID = DOMAIN_IDS["quadrotor_launch"]
FUZZ_DOMAIN_ID = DOMAIN_IDS["fuzz"]


@pytest.fixture(scope="session")
def ros_isolation():
    """Set ROS_AUTOMATIC_DISCOVERY_RANGE=LOCALHOST and a per-run ROS_DOMAIN_ID (restored at the end)."""
    saved = {k: os.environ.get(k) for k in ("ROS_DOMAIN_ID", "ROS_AUTOMATIC_DISCOVERY_RANGE")}
    os.environ["ROS_DOMAIN_ID"] = str(IN_PROCESS_DOMAIN_ID)
    os.environ["ROS_AUTOMATIC_DISCOVERY_RANGE"] = "LOCALHOST"
    yield IN_PROCESS_DOMAIN_ID
    for k, v in saved.items():
        if v is None:
            os.environ.pop(k, None)
        else:
            os.environ[k] = v


@pytest.fixture(scope="session")
def launch_domain_id():
    assert LAUNCH_DOMAIN_ID != IN_PROCESS_DOMAIN_ID
    return LAUNCH_DOMAIN_ID


@pytest.fixture(scope="session")
def quadrotor_launch_domain_id():
    assert len({QUADROTOR_LAUNCH_DOMAIN_ID, LAUNCH_DOMAIN_ID, IN_PROCESS_DOMAIN_ID}) == 3
    return QUADROTOR_LAUNCH_DOMAIN_ID


@pytest.fixture
def ctx(ros_isolation):
    """A fresh rclpy Context for one test: shutting it down never touches other test modules."""
    import rclpy

    context = rclpy.Context()
    rclpy.init(context=context)
    yield context
    rclpy.try_shutdown(context=context)
