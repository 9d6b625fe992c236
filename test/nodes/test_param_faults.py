"""Parameter-file faults generated from the parameter table (plcbf_ros/parameters.py): every filter and
method key and every node key (nodes.safety_filter_body.NODE_DEFAULTS, a view of it) given a value of the
wrong type (and numbers out of range) is a start-up error naming the key. A parameter added to the table
without validation makes this test fail."""
import pytest

import rclpy

from rclpy.parameter import Parameter  # noqa: E402

from plcbf_ros.config import FILTER_KEYS, ConfigError, load_filter  # noqa: E402
from plcbf_ros.nodes.common import StartupError, overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.nodes.safety_filter_body import NODE_DEFAULTS  # noqa: E402
from plcbf_ros.parameters import SCHEMA  # noqa: E402

CONFIG = "config/double_integrator.yaml"
# values of a wrong type for each declared type (and a negative number, out of range for every node number)
WRONG = {float: ["fast", [1.0], True], int: ["3", 2.5, True], str: [3, ["a"]], bool: ["yes", 2],
         dict: ["a", [1]], list: ["a", 3.0]}
NODE_WRONG = {float: ["fast", -5.0], int: ["3", -4], str: [3], bool: ["yes", 2]}


CONFIG_KEYS = sorted(k for k, p in SCHEMA.items() if p.kind in ("filter", "method") and k != "library")


@pytest.mark.parametrize("key", CONFIG_KEYS)
def test_every_filter_key_rejects_a_wrong_type_naming_the_key(key):
    assert set(FILTER_KEYS) <= set(CONFIG_KEYS) | {"library"}
    for value in WRONG[SCHEMA[key].type]:
        with pytest.raises(ConfigError) as exc:
            load_filter(CONFIG, overrides={key: value})
        assert key in str(exc.value).split(":")[0], (key, value, str(exc.value))


def _outside(p) -> list:
    """Values just outside an entry's bounds (the open lower bound itself included)."""
    step = 1 if p.type is int else 1e-6
    out = [] if p.low is None else [p.low - step] + ([p.low] if p.low_open else [])
    return out + ([] if p.high is None else [p.high + step])


@pytest.mark.parametrize("key", sorted(k for k in CONFIG_KEYS if SCHEMA[k].has_range))
def test_every_bounded_filter_key_rejects_a_value_outside_its_range(key):
    for value in _outside(SCHEMA[key]):
        with pytest.raises(ConfigError, match=rf"^{key}: must be") as exc:
            load_filter(CONFIG, overrides={key: value})
        assert "got" in str(exc.value), str(exc.value)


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
