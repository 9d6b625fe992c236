"""The safety_filter node's parameters against the table (plcbf_ros/parameters.py): every declared
parameter has a descriptor and a docs row and every documented one is declared; a filter key the
parameters file leaves out is declared with its default and can be set live (through the node's
parameter service, as ``ros2 param set`` does); an integer is taken for a double; read-only and
out-of-range values are refused with the reason. References: docs/node.md read with a regex, and
filters freshly built by load_filter with the new value."""
import re
from pathlib import Path

import numpy as np
import pytest

import rclpy
from rcl_interfaces.msg import ParameterType  # noqa: E402
from rcl_interfaces.srv import SetParameters  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402

from plcbf_ros.config import load_filter  # noqa: E402
from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.nodes.safety_filter_lifecycle import LifecycleSafetyFilterNode  # noqa: E402
from plcbf_ros.parameters import RCLPY_OWN, SCHEMA  # noqa: E402
from ros_helpers import spun_nodes  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"
DOCS = REPO / "docs" / "node.md"
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
U_NOM = np.array([0.5, 0.0])
NS = "params_test"


def documented() -> set:
    block = DOCS.read_text().split("<!-- parameters:begin -->")[1].split("<!-- parameters:end -->")[0]
    return {m.group(1) for m in re.finditer(r"^\| `([^`]+)` \|", block, re.M)}


def _file_without(*keys):
    return [p for p in overrides_from_file(DI_CONFIG, "safety_filter") if p.name not in keys]


@pytest.fixture(scope="module")
def spun(ros_isolation):
    def make():
        yield SafetyFilterNode(parameter_overrides=_file_without() + [Parameter("alpha", value=1)], namespace=NS)
        yield rclpy.create_node("params_test_helper", namespace=NS)

    with spun_nodes(make, 20.0) as ((node, helper), spin_until):
        yield node, helper, spin_until


def _step(filt):
    return filt.step(X_NEAR, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles), U_NOM)[0]


def test_every_declared_parameter_has_a_descriptor_and_a_docs_row_and_the_reverse(spun):
    node = spun[0]
    docs = documented()
    declared = set(node._parameters) - set(RCLPY_OWN)
    for name in declared:
        d = node.describe_parameter(name)
        assert d.name == name and d.description, name
        top = name.split(".")[0]
        assert top in docs, f"{name}: declared but no row in docs/node.md"
        p = SCHEMA[top]
        if p.declared == "dotted":
            continue
        assert d.read_only == (not p.live), name
        assert d.dynamic_typing == (p.type is list), name
        if p.has_range and p.type is float:
            r = d.floating_point_range[0]
            assert (r.from_value, r.to_value) == (-np.inf if p.low is None else p.low,
                                                  np.inf if p.high is None else p.high), name
        elif p.has_range and p.type is int:
            assert d.integer_range[0].from_value == p.low, name
        else:
            assert not d.floating_point_range and not d.integer_range, name
    for name in docs:
        if SCHEMA[name].declared == "node":
            assert name in declared, f"{name}: documented but not declared"
    assert "model_params.a_max" in declared and "barrier_margin" in declared and "halfplanes" in declared


def test_a_filter_key_the_file_leaves_out_is_set_live_through_the_parameter_service(spun):
    node, helper, spin_until = spun
    assert "barrier_margin" not in {p.name for p in _file_without()}
    assert node.get_parameter("barrier_margin").value == 0.0
    client = helper.create_client(SetParameters, f"/{NS}/safety_filter/set_parameters")
    spin_until(client.service_is_ready, "parameter service")
    compiled = node.filter._pure._cache_size()
    request = SetParameters.Request(parameters=[Parameter("barrier_margin", value=0.2).to_parameter_msg()])
    future = client.call_async(request)
    spin_until(future.done, "set_parameters answer")
    assert future.result().results[0].successful, future.result().results[0].reason
    assert node.get_parameter("barrier_margin").value == 0.2
    np.testing.assert_allclose(_step(node.filter), _step(load_filter(DI_CONFIG, overrides={"barrier_margin": 0.2})),
                               atol=1e-12)
    assert float(node.filter.params.barrier_margin) == 0.2
    assert node.filter._pure._cache_size() == compiled          # swapped into the compiled step
    node.set_parameters([Parameter("barrier_margin", value=0.0)])


def test_an_integer_is_taken_for_a_double_from_the_file_and_live(spun):
    node = spun[0]
    assert node.get_parameter("alpha").type_ == Parameter.Type.DOUBLE     # the override was the integer 1
    (res,) = node.set_parameters([Parameter("alpha", value=2)])
    assert res.successful, res.reason
    p = node.get_parameter("alpha")
    assert p.type_ == Parameter.Type.DOUBLE and p.value == 2.0
    np.testing.assert_allclose(_step(node.filter), _step(load_filter(DI_CONFIG, overrides={"alpha": 2.0})),
                               atol=1e-12)
    (res,) = node.set_parameters([Parameter("state_timeout", value=3)])
    assert res.successful and node.runtime.timeouts["state"] == 3.0
    node.set_parameters([Parameter("alpha", value=1.0), Parameter("state_timeout", value=0.5)])


def test_a_read_only_parameter_is_refused_with_the_reason(spun):
    node = spun[0]
    assert node.describe_parameter("horizon").read_only
    assert "read-only" in node.describe_parameter("horizon").additional_constraints
    (res,) = node.set_parameters([Parameter("horizon", value=3.0)])
    assert not res.successful and res.reason == "Trying to set a read-only parameter: horizon."
    assert node.get_parameter("horizon").value == 5.0


@pytest.mark.parametrize("name, value, reason", [
    ("robot_radius", -0.5, "robot_radius out of range"),          # below the descriptor's range (rclpy)
    ("alpha", 0.0, "alpha: must be > 0, got 0.0"),               # at the range's edge, refused by the schema
    ("mode", "bogus", "mode: unknown 'bogus'"),
    ("alpha", "fast", "Wrong parameter type"),
])
def test_an_invalid_value_is_refused_with_the_reason(spun, name, value, reason):
    node = spun[0]
    before = node.get_parameter(name).value
    (res,) = node.set_parameters([Parameter(name, value=value)])
    assert not res.successful and reason in res.reason, res.reason
    assert node.get_parameter(name).value == before


def test_the_managed_node_declares_structural_parameters_writable_while_unconfigured(ros_isolation):
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LifecycleSafetyFilterNode(parameter_overrides=_file_without("lifecycle"), namespace="params_lc",
                                         context=context)
        d = node.describe_parameter("horizon")
        assert not d.read_only and "unconfigured" in d.additional_constraints
        assert node.set_parameters([Parameter("horizon", value=3)])[0].successful     # integer for the double
        assert node.get_parameter("horizon").value == 3.0
        (res,) = node.set_parameters([Parameter("max_obstacles", value=0)])
        assert not res.successful and "max_obstacles" in res.reason
        assert node.describe_parameter("max_obstacles").integer_range[0].from_value == 1
        (res,) = node.set_parameters([Parameter("integrator", value="rk45")])      # checked by the schema also
        assert not res.successful and res.reason.startswith("integrator: unknown 'rk45'")   # while unconfigured
        assert node.describe_parameter("model").type == ParameterType.PARAMETER_STRING
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
