"""The unfiltered modes keep the contract "every published command is finite and inside the input box":
pass_through and shadow publish the nominal clipped to the box (bench/fuzz_node.py found 1e300 forwarded)."""
import numpy as np
import pytest

from plcbf_ros.core.status import Status
from plcbf_ros.runtime import FilterRuntime

X_FAR = np.array([-8.0, 3.0, 0.5, 0.0])
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])


@pytest.mark.parametrize("mode", ["pass_through", "shadow"])
@pytest.mark.parametrize("u_nom", [[1e300, -1e300], [5.0, 0.1], [-0.2, 0.3]])
def test_unfiltered_modes_publish_the_nominal_clipped_to_the_box(di_shipped, mode, u_nom):
    lo, hi = np.asarray(di_shipped.params.u_min, float), np.asarray(di_shipped.params.u_max, float)
    rt = FilterRuntime(di_shipped, {"state": 0.5, "nominal": 0.5}, mode=mode)
    rt.on_state(X_FAR, 1.0)
    rt.on_obstacles(OBSTACLE, 1.0)
    d = rt.on_nominal(np.array(u_nom), 1.01)
    assert d.status == Status.OK
    expected = np.minimum(np.maximum(np.array(u_nom), lo), hi)     # the box, elementwise
    assert np.array_equal(d.u, expected)
    assert np.all(d.u >= lo) and np.all(d.u <= hi)
    assert np.array_equal(d.u_nom, u_nom)        # the diagnostics still report what the planner asked
