"""The safety_filter node in-process: real rclpy messages in, cmd / diagnostics / visualisation out.

One filter node per module (its JIT warm-up is the expensive part) and one helper node, spun
together by one SingleThreadedExecutor. Every wait is a spin_once loop on a condition with a
deadline. The node's inputs are shared between tests, so each test first feeds good data.
"""
import array
import time
from pathlib import Path

import numpy as np
import pytest

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2, PointField  # noqa: E402
from std_msgs.msg import Float64MultiArray, String  # noqa: E402
from visualization_msgs.msg import MarkerArray  # noqa: E402

from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import StartupError, overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter import SafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402


DI_CONFIG = Path(__file__).resolve().parents[2] / "config" / "double_integrator.yaml"
STATE_NAMES = ["px", "py", "vx", "vy"]
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])       # heading at the obstacle: non-zero intervention
U_NOM = np.array([0.5, 0.0])
# Long enough that no test depends on how fast this machine answers; the stale-state test shortens it
# (a live parameter) and waits on the node clock.
STATE_TIMEOUT = 60.0
STALE_TIMEOUT = 0.2
WAIT_S = 10.0


def _overrides(**changes):
    """The shipped safety_filter parameters with ``changes`` replacing / adding entries."""
    base = [p for p in overrides_from_file(DI_CONFIG, "safety_filter") if p.name not in changes]
    return base + [Parameter(k, value=v) for k, v in changes.items()]


class Harness:
    """Publishers of the filter's inputs and recorders of its outputs, on a helper node."""

    def __init__(self, node, filter_node, executor):
        self.node, self.filter_node, self.ex = node, filter_node, executor
        self.pub_state = node.create_publisher(JointState, "state", 10)
        self.pub_obs = node.create_publisher(PointCloud2, "obstacles", 10)
        self.pub_nominal = node.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        self.cmds, self.diags, self.selected, self.markers = [], [], [], []
        node.create_subscription(Float64MultiArray, "cmd", lambda m: self.cmds.append(np.array(m.data)), 50)
        node.create_subscription(DiagnosticArray, "/diagnostics", self._on_diag, 50)
        node.create_subscription(String, "/safety_filter/selected_policy", lambda m: self.selected.append(m.data), 50)
        node.create_subscription(MarkerArray, "/safety_filter/rollouts", self.markers.append, 10)

    def _on_diag(self, msg):
        for st in msg.status:
            if "PL-CBF" in st.name:
                self.diags.append(st)

    def spin_until(self, cond, timeout=WAIT_S, what="condition"):
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            self.ex.spin_once(timeout_sec=0.02)

    @property
    def runtime(self):
        return self.filter_node.runtime

    # ------------------------------------------------------------------ inputs
    def send_state_msg(self, msg, expect_fault: bool):
        """Publish a JointState and wait until the filter has taken it (as value or as fault)."""
        inp = self.runtime.inputs["state"]
        stamp0 = inp.stamp
        if expect_fault:
            inp.fault = None          # so the wait below sees this message's fault
        self.pub_state.publish(msg)
        if expect_fault:
            self.spin_until(lambda: inp.fault is not None, what="state fault")
        else:
            self.spin_until(lambda: inp.stamp != stamp0 and inp.fault is None, what="state")

    def send_state(self, x=X_NEAR, names=STATE_NAMES):
        self.send_state_msg(conv.joint_state_from_state(x, names, None), expect_fault=False)

    def send_obstacles_msg(self, msg, expect_fault: bool):
        inp = self.runtime.inputs["obstacles"]
        stamp0 = inp.stamp
        if expect_fault:
            inp.fault = None
        self.pub_obs.publish(msg)
        if expect_fault:
            self.spin_until(lambda: inp.fault is not None, what="obstacles fault")
        else:
            self.spin_until(lambda: inp.stamp != stamp0 and inp.fault is None, what="obstacles")

    def send_obstacles(self, obs=OBSTACLE):
        self.send_obstacles_msg(conv.obstacles_to_cloud(obs, "map", None), expect_fault=False)

    def good_inputs(self):
        self.send_state()
        self.send_obstacles()

    def nominal(self, data):
        """Publish one nominal command; return (cmd, the diagnostic published with it).

        ``self.round_trip_ms``: publish to the answer's arrival here, which contains the node's handling."""
        n_cmd, n_diag = len(self.cmds), len(self.diags)
        msg = Float64MultiArray()
        msg.data = array.array("d", [float(v) for v in data])
        t0 = time.perf_counter()
        self.pub_nominal.publish(msg)

        def answered():
            return len(self.cmds) > n_cmd and any(_has_key(d, "cmd") for d in self.diags[n_diag:])

        self.spin_until(answered, what="cmd + diagnostics")
        self.round_trip_ms = (time.perf_counter() - t0) * 1e3
        assert len(self.cmds) == n_cmd + 1, "one cmd per nominal"
        diag = next(d for d in self.diags[n_diag:] if _has_key(d, "cmd"))
        return self.cmds[-1], diag


def _has_key(st, key):
    """Whether the status gives ``key`` a value (every message carries every key; 'n/a': none)."""
    return any(kv.key == key and kv.value != "n/a" for kv in st.values)


def _values(st):
    return {kv.key: kv.value for kv in st.values}


def _level(st):
    return st.level[0] if isinstance(st.level, (bytes, bytearray)) else int(st.level)


@pytest.fixture(scope="module")
def harness(ros_isolation):
    rclpy.init()
    filter_node = helper = ex = None
    try:
        # The tests send nominals at their own pace, so deadlines are not what they check (control_period
        # 5 s), and they compare the fallback with the safest policy at the last state as received
        # (stale_state_rule last_state; the default 'predict' rule: test/runtime/test_runtime_stale.py).
        filter_node = SafetyFilterNode(parameter_overrides=_overrides(state_timeout=STATE_TIMEOUT,
                                                                      nominal_timeout=0.0, control_period=5.0,
                                                                      stale_state_rule="last_state"))
        helper = rclpy.create_node("filter_node_test_helper")
        ex = SingleThreadedExecutor()
        ex.add_node(filter_node)
        ex.add_node(helper)
        h = Harness(helper, filter_node, ex)
        # discovery: every publisher matched both ways before any test publishes
        h.spin_until(lambda: all(p.get_subscription_count() >= 1 for p in (h.pub_state, h.pub_obs, h.pub_nominal))
                     and filter_node.pub_cmd.get_subscription_count() >= 1
                     and filter_node.pub_diag.get_subscription_count() >= 1
                     and filter_node.pub_sel.get_subscription_count() >= 1
                     and filter_node.pub_markers.get_subscription_count() >= 1, what="discovery")
        yield h
    finally:
        if ex is not None:
            ex.shutdown(timeout_sec=1.0)
        for n in (helper, filter_node):
            if n is not None:
                n.destroy_node()
        rclpy.try_shutdown()


def _reference(di_shipped, x, u_nom, obstacles=OBSTACLE):
    return di_shipped.step(x, make_snapshot(obstacles, 1.0, di_shipped.spec.max_obstacles), u_nom)


def _safest(di_shipped, x):
    _, info = _reference(di_shipped, x, np.zeros(2))
    return np.asarray(info.u_policy)[int(np.argmax(info.H))]


# ---------------------------------------------------------------------------- tests

def test_cmd_equals_core_filter(harness, di_shipped):
    harness.good_inputs()
    cmd, diag = harness.nominal(U_NOM)
    u_ref, info = _reference(di_shipped, X_NEAR, U_NOM)
    assert int(info.status) == 0 and np.linalg.norm(u_ref - U_NOM) > 0.1   # a real intervention
    np.testing.assert_allclose(cmd, u_ref, rtol=0, atol=1e-12)
    v = _values(diag)
    assert _level(diag) == 0
    assert v["status_code"] == "0"
    assert v["selected_policy"] == di_shipped.policy_names[int(info.selected)]
    for name, h in zip(di_shipped.policy_names, np.asarray(info.H)):
        assert float(v[f"H.{name}"]) == pytest.approx(float(h), abs=1e-12)
    # Callback entry to cmd published contains the step, and lies inside this test's publish-to-answer time.
    assert 0 < float(v["solve_time_ms"]) <= float(v["node_latency_ms"]) <= harness.round_trip_ms, (
        v["solve_time_ms"], v["node_latency_ms"], harness.round_trip_ms)
    assert float(v["intervention_norm"]) == pytest.approx(float(np.linalg.norm(u_ref - U_NOM)), abs=1e-12)


def _qp_by_active_sets(u_nom, a, b, lo, hi):
    """argmin ||u - u_nom||^2 over lo <= u <= hi, a . u >= b, by enumerating every active set (each input
    free, at lo or at hi; the half-space active or not): the KKT point of each face is the projection of
    u_nom onto its affine hull, and the feasible one nearest u_nom is the optimum (NumPy, no library QP)."""
    m, best = len(u_nom), None
    for bounds in np.ndindex(*(3,) * m):
        at = np.array(bounds)                      # 0 free, 1 at lo, 2 at hi
        u = np.where(at == 1, lo, np.where(at == 2, hi, u_nom)).astype(float)
        fixed = at > 0
        for halfspace_active in (False, True):
            v = u.copy()
            if halfspace_active:
                a_free = np.where(fixed, 0.0, a)
                if not np.any(a_free):
                    continue
                v = v + (b - a @ v) / (a_free @ a_free) * a_free
            if np.all(v >= lo - 1e-12) and np.all(v <= hi + 1e-12) and a @ v >= b - 1e-12:
                if best is None or np.sum((v - u_nom) ** 2) < np.sum((best - u_nom) ** 2) - 1e-15:
                    best = v
    return best


def test_cmd_is_the_hand_solved_qp_of_the_reported_constraint(harness):
    """The published cmd solves the CBF-QP of eq. 13 for the constraint the step reports: a = LgH and
    b = -alpha (H - barrier_margin) - LfH of the selected policy, solved here by enumerating active sets."""
    harness.good_inputs()
    cmd, diag = harness.nominal(U_NOM)
    d = harness.runtime.last_decision
    filt = harness.filter_node.filter
    sel = int(d.info.selected)
    p = filt.params
    a = np.asarray(d.info.LgH, float)[sel]
    b = -float(np.asarray(p.alphas)[sel]) * (float(np.asarray(d.info.H)[sel]) - float(p.barrier_margin)) \
        - float(np.asarray(d.info.LfH)[sel])
    lo, hi = np.asarray(p.u_min, float), np.asarray(p.u_max, float)
    assert _values(diag)["status_code"] == "0" and float(d.info.verify_scale) == 1.0
    assert a @ np.clip(U_NOM, lo, hi) < b - 1e-3          # the nominal violates the constraint: the QP acts
    u_hand = _qp_by_active_sets(U_NOM, a, b, lo, hi)
    assert a @ u_hand == pytest.approx(b, abs=1e-9)       # ... and the answer sits on it
    np.testing.assert_allclose(cmd, u_hand, rtol=0, atol=1e-9)


def test_selected_policy_topic(harness, di_shipped):
    harness.good_inputs()
    n = len(harness.selected)
    harness.nominal(U_NOM)
    harness.spin_until(lambda: len(harness.selected) > n, what="~/selected_policy")
    _, info = _reference(di_shipped, X_NEAR, U_NOM)
    assert harness.selected[-1] == di_shipped.policy_names[int(info.selected)]


def test_rollout_markers_one_per_policy(harness, di_shipped):
    harness.good_inputs()
    n = len(harness.markers)
    # markers are rate limited (rollout_marker_period 0.2 s): wait past it, then filter once more
    t0 = time.monotonic()
    harness.spin_until(lambda: time.monotonic() - t0 > 0.25, what="marker period")
    harness.send_state()
    harness.nominal(U_NOM)
    harness.spin_until(lambda: len(harness.markers) > n, what="~/rollouts")
    markers = harness.markers[-1].markers
    names = list(di_shipped.policy_names)
    assert len(markers) == len(names)
    assert sorted(m.id for m in markers) == list(range(len(names)))
    assert [m.text for m in sorted(markers, key=lambda m: m.id)] == names
    steps = di_shipped.spec.horizon_steps
    assert all(len(m.points) == steps + 1 for m in markers)
    assert markers[0].points[0].x == pytest.approx(X_NEAR[0])


def test_sensing_range_is_fixed_while_running(harness):
    """sensing_range is a filter key (the sensing frontier is compiled into the step): refused live with the
    reason; the disk marker it also draws is checked in test_marker_frame.py with a start-up value."""
    res = harness.filter_node.set_parameters([Parameter("sensing_range", value=13.0)])[0]
    assert not res.successful and "sensing_range" in res.reason
    assert harness.filter_node.sensing_range == 0.0


def test_stale_state_gives_fallback_and_error(harness, di_shipped):
    node = harness.filter_node
    harness.good_inputs()
    stamp = harness.runtime.inputs["state"].stamp
    assert node.set_parameters([Parameter("state_timeout", value=STALE_TIMEOUT)])[0].successful
    try:
        harness.spin_until(lambda: node.get_clock().now().nanoseconds * 1e-9 - stamp > STALE_TIMEOUT + 0.05,
                           what="state to go stale")
        cmd, diag = harness.nominal(U_NOM)
    finally:
        node.set_parameters([Parameter("state_timeout", value=STATE_TIMEOUT)])
    assert _level(diag) == 2
    assert "state" in diag.message and "old" in diag.message
    v = _values(diag)
    assert v["status_code"] == "10"
    np.testing.assert_allclose(cmd, _safest(di_shipped, X_NEAR), rtol=0, atol=1e-12)
    # The diagnostics describe the fallback that was published, not the last QP ('stop' at X_NEAR: brake).
    np.testing.assert_allclose(cmd, [-0.5, 0.0], rtol=0, atol=1e-12)
    assert v["selected_policy"] == "stop" and v["fallback"] == "True"
    assert v["qp_feasible"] == "n/a" and v["intervening"] == "True"
    assert float(v["intervention_norm"]) == pytest.approx(float(np.linalg.norm(cmd - U_NOM)), abs=1e-12)
    # recovery
    harness.send_state()
    cmd, diag = harness.nominal(U_NOM)
    assert _values(diag)["status_code"] == "0" and _level(diag) == 0
    np.testing.assert_allclose(cmd, _reference(di_shipped, X_NEAR, U_NOM)[0], rtol=0, atol=1e-12)


def test_nan_state_is_rejected(harness, di_shipped):
    harness.good_inputs()
    bad = JointState(name=STATE_NAMES, position=[float("nan"), 0.2, 1.5, 0.0])
    harness.send_state_msg(bad, expect_fault=True)
    cmd, diag = harness.nominal(U_NOM)
    assert np.all(np.isfinite(cmd))
    assert _level(diag) == 2
    assert "non-finite" in diag.message and "px" in diag.message
    np.testing.assert_allclose(cmd, _safest(di_shipped, X_NEAR), rtol=0, atol=1e-12)  # last good state
    harness.send_state()
    assert _values(harness.nominal(U_NOM)[1])["status_code"] == "0"


def test_wrong_state_names(harness):
    harness.good_inputs()
    bad = JointState(name=["x", "py", "vx", "vy"], position=list(X_NEAR))
    harness.send_state_msg(bad, expect_fault=True)
    cmd, diag = harness.nominal(U_NOM)
    assert np.all(np.isfinite(cmd))
    assert _level(diag) == 2
    assert "'px'" in diag.message and "'x'" in diag.message
    assert _values(diag)["status_code"] == "20"
    harness.send_state()
    assert _values(harness.nominal(U_NOM)[1])["status_code"] == "0"


def test_cloud_without_radius(harness):
    harness.good_inputs()
    fields = [PointField(name=n, offset=4 * i, datatype=PointField.FLOAT32, count=1)
              for i, n in enumerate(("x", "y", "z", "vx", "vy", "vz"))]
    data = np.zeros(6, "<f4").tobytes()
    cloud = PointCloud2(height=1, width=1, fields=fields, is_bigendian=False, point_step=24, row_step=24,
                        data=array.array("B", data), is_dense=True)
    harness.send_obstacles_msg(cloud, expect_fault=True)
    cmd, diag = harness.nominal(U_NOM)
    assert np.all(np.isfinite(cmd))
    assert _level(diag) == 2
    assert "radius" in diag.message
    assert _values(diag)["status_code"] == "22"
    harness.send_obstacles()
    assert _values(harness.nominal(U_NOM)[1])["status_code"] == "0"


def test_default_point_cloud_means_no_obstacles(harness, di_shipped):
    """A default PointCloud2() (0 points, no fields) is an empty obstacle list, not a bad cloud."""
    harness.good_inputs()
    harness.send_obstacles_msg(PointCloud2(), expect_fault=False)
    assert harness.runtime.inputs["obstacles"].value.shape == (0, 7)
    cmd, diag = harness.nominal(U_NOM)
    v = _values(diag)
    assert v["status_code"] == "0" and _level(diag) == 0
    u_free, info = _reference(di_shipped, X_NEAR, U_NOM, obstacles=np.zeros((0, 7)))
    np.testing.assert_allclose(cmd, u_free, rtol=0, atol=1e-12)
    np.testing.assert_allclose(cmd, U_NOM, rtol=0, atol=1e-12)        # nothing to avoid: unchanged
    assert v["intervening"] == "False" and v["fallback"] == "False"
    harness.send_obstacles()


def test_nan_nominal_gives_finite_cmd(harness, di_shipped):
    harness.good_inputs()
    cmd, diag = harness.nominal([float("nan"), 0.0])
    assert np.all(np.isfinite(cmd))
    assert _values(diag)["status_code"] == "3"
    np.testing.assert_allclose(cmd, _reference(di_shipped, X_NEAR, np.full(2, np.nan))[0], rtol=0, atol=1e-12)
    harness.send_state()
    cmd, diag = harness.nominal(U_NOM)
    assert _values(diag)["status_code"] == "0"


@pytest.mark.parametrize("name, value", [
    ("horizon", -1.0),
    ("integrator", "bogus"),
    ("library_file", "no_such_library.yaml"),
    ("state_timeout", -1.0),
    ("fallback_mode", "bogus"),
    ("executor", "multi"),
    ("realtime_priority", 120),
    ("path_topic", ""),
])
def test_invalid_parameter_raises_startup_error(harness, name, value):
    with pytest.raises(StartupError, match=name) as exc_info:
        SafetyFilterNode(parameter_overrides=_overrides(**{name: value}), namespace="startup_error_test")
    assert exc_info.value.node_name == "safety_filter"


def test_every_node_parameter_is_known_to_the_core_config():
    """load_filter() on a node parameters file must accept every node-only key."""
    from plcbf_ros.config import NODE_ONLY_KEYS
    from plcbf_ros.nodes.safety_filter_body import NODE_DEFAULTS

    assert set(NODE_DEFAULTS) <= NODE_ONLY_KEYS, sorted(set(NODE_DEFAULTS) - NODE_ONLY_KEYS)


def _context_with_params_file(path):
    ctx = rclpy.Context()
    ctx.init(args=["--ros-args", "--params-file", str(path)])
    return ctx


@pytest.mark.parametrize("namespace", ["", "robot1", "fleet/robot2"])
def test_shipped_params_file_reaches_the_node_in_any_namespace(harness, namespace):
    """The configs are keyed '/**/safety_filter', so rcl hands them to the node under a namespace."""
    ctx = _context_with_params_file(DI_CONFIG)
    try:
        node = rclpy.create_node("safety_filter", namespace=namespace, context=ctx,
                                 automatically_declare_parameters_from_overrides=True)
        assert node.get_parameter("model").value == "double_integrator"
        assert node.get_parameter("horizon").value > 0
        node.destroy_node()
    finally:
        ctx.try_shutdown()


def test_params_file_for_another_namespace_names_the_key_to_use(harness, tmp_path):
    """A block keyed 'safety_filter' only matches the root namespace: the error says what to write."""
    cfg = tmp_path / "root_only.yaml"
    cfg.write_text(DI_CONFIG.read_text().replace("/**/safety_filter:", "safety_filter:"))
    ctx = _context_with_params_file(cfg)
    try:
        with pytest.raises(StartupError, match=r"/robot1/safety_filter.*'/\*\*/safety_filter'"):
            SafetyFilterNode(namespace="robot1", context=ctx)
    finally:
        ctx.try_shutdown()
