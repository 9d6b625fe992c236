"""ROS isolation for the in-process and multi-process ROS tests.

Every test process talks DDS only on localhost and on its own domain (derived from the pid), so
parallel runs of the suite (or other users on the machine) never see each other's topics. The
variables are set before any ``rclpy.init`` (the fixtures below are what the ROS tests init from).
"""
import os

import pytest

IN_PROCESS_DOMAIN_ID = 1 + os.getpid() % 200
# The multi-process launcher tests use different domains than the in-process tests (and each other).
LAUNCH_DOMAIN_ID = 1 + (IN_PROCESS_DOMAIN_ID + 99) % 200
QUADROTOR_LAUNCH_DOMAIN_ID = 1 + (IN_PROCESS_DOMAIN_ID + 49) % 200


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
