"""Parameter-file faults generated from the parameter tables (issue 15): every filter key
(config.FILTER_KEYS) and every node key (nodes.safety_filter.NODE_DEFAULTS) given a value of the
wrong type (and numbers out of range) is a start-up error naming the key. A parameter added to either
table without validation makes this test fail."""
import pytest

import rclpy

from rclpy.parameter import Parameter  # noqa: E402

from plcbf_ros.config import FILTER_KEYS, ConfigError, load_filter  # noqa: E402
from plcbf_ros.nodes.common import StartupError, overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.nodes.safety_filter_body import NODE_DEFAULTS  # noqa: E402

CONFIG = "config/double_integrator.yaml"
# values of a wrong type for each declared type (and a negative number, out of range for every node number)
WRONG = {float: ["fast", [1.0], True], int: ["3", 2.5, True], str: [3, ["a"]], bool: ["yes", 2],
         dict: ["a", [1]], list: ["a", 3.0]}
NODE_WRONG = {float: ["fast", -5.0], int: ["3", -4], str: [3], bool: ["yes", 2]}


@pytest.mark.parametrize("key", sorted(k for k in FILTER_KEYS if k != "library"))
def test_every_filter_key_rejects_a_wrong_type_naming_the_key(key):
    for value in WRONG[FILTER_KEYS[key]]:
        with pytest.raises(ConfigError) as exc:
            load_filter(CONFIG, overrides={key: value})
        assert key in str(exc.value).split(":")[0], (key, value, str(exc.value))


@pytest.fixture(scope="module")
def rclpy_context(ros_isolation):
    rclpy.init()
    yield
    rclpy.try_shutdown()


@pytest.mark.parametrize("key", sorted(NODE_DEFAULTS))
def test_every_node_key_rejects_a_wrong_value_naming_the_key(rclpy_context, key):
    base = [p for p in overrides_from_file(CONFIG, "safety_filter") if p.name != key]
    for i, value in enumerate(NODE_WRONG[type(NODE_DEFAULTS[key])]):
        with pytest.raises(StartupError) as exc:
            SafetyFilterNode(parameter_overrides=base + [Parameter(key, value=value)], namespace=f"pf_{key}_{i}")
        assert key in str(exc.value), (key, value, str(exc.value))
