"""The managed safety_filter (``lifecycle: true``) driven through its lifecycle services, and the input QoS.

One managed node (namespace ``lc``) and one helper node in their own rclpy Context, spun by one
SingleThreadedExecutor; the transitions go through ``~/change_state`` / ``~/get_state`` (what a
lifecycle manager calls). The node is shared by the tests of this module (configure compiles the step),
but every test first brings it to the state it starts from (``Managed.to``) and puts back any parameter
it changes, so each one also runs alone; the shutdown test finalizes it and the next test gets a new one.
A "no cmd" phase (unconfigured, inactive) is followed by a later nominal with another value once the node
is active: exactly one cmd arrives, the answer to that nominal, so a dead node cannot pass. States:
unconfigured -> configure (inactive: inputs taken, no cmd) -> activate (cmd = the core step on the same
inputs) -> deactivate (no cmd) -> cleanup -> configure with a new alpha; a bad parameter fails configure
and leaves it unconfigured. The node's QoS: ``state_qos: best_effort`` (the helper's state publisher is
best effort), ``obstacles_durability: transient_local`` (the obstacles are published once, before the
filter node exists), default ``nominal_qos`` reliable (does not match a best-effort publisher).
"""
import array
import functools
import os
import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

import rclpy

from diagnostic_msgs.msg import DiagnosticArray  # noqa: E402
from lifecycle_msgs.msg import Transition  # noqa: E402
from lifecycle_msgs.srv import ChangeState, GetState  # noqa: E402
from rclpy.executors import SingleThreadedExecutor  # noqa: E402
from rclpy.lifecycle import TransitionCallbackReturn  # noqa: E402
from rclpy.parameter import Parameter  # noqa: E402
from rclpy.qos import DurabilityPolicy, QoSProfile, ReliabilityPolicy  # noqa: E402
from sensor_msgs.msg import JointState, PointCloud2  # noqa: E402
from std_msgs.msg import Float64MultiArray  # noqa: E402

from plcbf_ros.config import load_filter  # noqa: E402
from plcbf_ros.core.snapshot import make_snapshot  # noqa: E402
from plcbf_ros.nodes.common import overrides_from_file  # noqa: E402
from plcbf_ros.nodes.safety_filter_lifecycle import LifecycleSafetyFilterNode  # noqa: E402
from plcbf_ros.ros import conversions as conv  # noqa: E402

REPO = Path(__file__).resolve().parents[2]
DI_CONFIG = REPO / "config" / "double_integrator.yaml"
OBSTACLE = np.array([[0.0, 0.0, 0.0, 0.0, 0.0, 0.0, 1.0]])
X_NEAR = np.array([-5.0, 0.2, 1.5, 0.0])
U_NOM = np.array([0.5, 0.0])
U_LATER = np.array([0.3, -0.2])     # the marker nominal sent after a "no cmd" phase (its answer differs)
WAIT_S = 10.0
COMPILE_S = 180.0          # configure JIT-compiles the step (2 slow shared cores)
QUIET_S = 0.6              # "no cmd" = none within this long after a nominal was taken
FQN = "/lc/safety_filter"
NODE_PARAMS = {"state_qos": "best_effort", "obstacles_durability": "transient_local", "nominal_timeout": 0.0,
               "state_timeout": 5.0, "status_period": 0.1, "lifecycle": True}
SHIPPED_ALPHA = 1.0
# From a state to a later one in STATES (up) or an earlier one (down): the transition to take.
STATES = ("unconfigured", "inactive", "active")
STEP = {("unconfigured", 1): Transition.TRANSITION_CONFIGURE, ("inactive", 1): Transition.TRANSITION_ACTIVATE,
        ("active", -1): Transition.TRANSITION_DEACTIVATE, ("inactive", -1): Transition.TRANSITION_CLEANUP}


def _overrides(path=DI_CONFIG, **changes):
    base = [p for p in overrides_from_file(path, "safety_filter") if p.name not in changes]
    return base + [Parameter(k, value=v) for k, v in changes.items()]


class Managed:
    def __init__(self, context):
        self.context = context
        self.helper = rclpy.create_node("lifecycle_test_helper", namespace="lc", context=context)
        self.ex = SingleThreadedExecutor(context=context)
        self.ex.add_node(self.helper)
        h = self.helper
        # Published once, before the filter node exists: only a transient_local reader gets it.
        static = QoSProfile(depth=1, reliability=ReliabilityPolicy.RELIABLE, durability=DurabilityPolicy.TRANSIENT_LOCAL)
        self.pub_map = h.create_publisher(PointCloud2, "obstacles", static)
        self.pub_map.publish(conv.obstacles_to_cloud(OBSTACLE, "map", None))
        self.pub_state = h.create_publisher(JointState, "state", QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))          # as a SensorDataQoS driver
        self.pub_nominal = h.create_publisher(Float64MultiArray, "nominal_cmd", 10)
        self.pub_nominal_be = h.create_publisher(Float64MultiArray, "nominal_cmd", QoSProfile(
            depth=10, reliability=ReliabilityPolicy.BEST_EFFORT))
        self.cmds, self.diags = [], []
        h.create_subscription(Float64MultiArray, "cmd", lambda m: self.cmds.append(np.array(m.data)), 50)
        h.create_subscription(DiagnosticArray, "/diagnostics", lambda m: self.diags.extend(
            s for s in m.status if s.hardware_id == FQN), 50)
        self.change = h.create_client(ChangeState, f"{FQN}/change_state")
        self.get = h.create_client(GetState, f"{FQN}/get_state")
        self.node = LifecycleSafetyFilterNode(parameter_overrides=_overrides(**NODE_PARAMS), namespace="lc",
                                              context=context)
        self.ex.add_node(self.node)
        self.spin_until(lambda: self.change.service_is_ready() and self.get.service_is_ready(), what="services")

    def close(self):
        self.ex.shutdown(timeout_sec=1.0)
        for n in (self.node, self.helper):
            n.destroy_node()

    @property
    def finalized(self) -> bool:
        return self.node._state_machine.current_state[1] == "finalized"

    def spin_until(self, cond, timeout=WAIT_S, what="condition"):
        deadline = time.monotonic() + timeout
        while not cond():
            if time.monotonic() > deadline:
                raise AssertionError(f"timed out after {timeout} s waiting for {what}")
            self.ex.spin_once(timeout_sec=0.02)

    def spin_for(self, seconds):
        deadline = time.monotonic() + seconds
        while time.monotonic() < deadline:
            self.ex.spin_once(timeout_sec=0.02)

    def call(self, client, request, timeout=WAIT_S):
        fut = client.call_async(request)
        self.spin_until(fut.done, timeout, what=f"{client.srv_name}")
        return fut.result()

    def transition(self, tid, timeout=WAIT_S) -> bool:
        return self.call(self.change, ChangeState.Request(transition=Transition(id=tid)), timeout).success

    def state(self) -> str:
        return self.call(self.get, GetState.Request()).current_state.label

    def to(self, label: str) -> None:
        """Bring the node to ``label`` (one of STATES) from wherever the last test left it."""
        while (now := self.state()) != label:
            up = 1 if STATES.index(label) > STATES.index(now) else -1
            assert self.transition(STEP[(now, up)], COMPILE_S), f"{now} -> {label}"

    def feed_state(self, x=X_NEAR):
        rt = self.node.runtime
        s0 = rt.inputs["state"].stamp
        self.pub_state.publish(conv.joint_state_from_state(x, ["px", "py", "vx", "vy"], None))
        self.spin_until(lambda: rt.inputs["state"].stamp != s0, what="state (best-effort publisher)")

    def nominal(self, expect_cmd: bool, u=U_NOM):
        n = len(self.cmds)
        msg = Float64MultiArray()
        msg.data = array.array("d", u)
        self.pub_nominal.publish(msg)
        if expect_cmd:
            self.spin_until(lambda: len(self.cmds) > n, what="cmd")
            return self.cmds[-1]
        self.spin_for(QUIET_S)
        assert len(self.cmds) == n, "a cmd was published by a node that is not active"
        return None

    def only_the_later_answer(self):
        """After a "no cmd" phase: once active (inputs fed), the marker nominal U_LATER gets exactly one cmd,
        its own answer (the nominal sent in the silent phase was dropped, neither answered late nor queued)."""
        n = len(self.cmds)
        self.to("active")
        self.spin_until(lambda: self.pub_nominal.get_subscription_count() >= 1, what="nominal discovery")
        self.spin_until(lambda: self.node.runtime.inputs["obstacles"].stamp is not None, what="static obstacles")
        self.feed_state()
        cmd = self.nominal(expect_cmd=True, u=U_LATER)
        self.spin_for(QUIET_S)
        assert len(self.cmds) == n + 1, self.cmds[n:]
        assert np.linalg.norm(_reference(U_LATER) - _reference(U_NOM)) > 1e-3    # the two answers differ
        np.testing.assert_allclose(cmd, _reference(U_LATER), rtol=0, atol=1e-12)


@pytest.fixture(scope="module")
def lifecycle_context(ros_isolation):
    context = rclpy.Context()
    rclpy.init(context=context)
    held = {}
    try:
        yield context, held
    finally:
        if held.get("m") is not None:
            held["m"].close()
        rclpy.try_shutdown(context=context)


@pytest.fixture
def managed(lifecycle_context):
    """The module's managed node (a new one after the shutdown test finalized it)."""
    context, held = lifecycle_context
    if held.get("m") is not None and held["m"].finalized:
        held.pop("m").close()
    if held.get("m") is None:
        held["m"] = Managed(context)
    return held["m"]


@functools.lru_cache(maxsize=None)
def _reference_filter(alpha=None):
    return load_filter(DI_CONFIG, overrides=None if alpha is None else {"alpha": alpha})


def _reference(u_nom=U_NOM, alpha=None):
    filt = _reference_filter(alpha)
    filt.reset()
    return np.asarray(filt.step(X_NEAR, make_snapshot(OBSTACLE, 1.0, filt.spec.max_obstacles),
                                np.asarray(u_nom, float))[0])


def test_unconfigured_node_has_no_filter_and_no_cmd(managed):
    managed.to("unconfigured")
    assert managed.node.filter is None
    managed.spin_until(lambda: managed.pub_nominal.get_subscription_count() == 0, what="no nominal subscription")
    managed.nominal(expect_cmd=False)
    managed.only_the_later_answer()


def test_configure_compiles_and_stays_inactive(managed):
    managed.to("unconfigured")
    n_diag = len(managed.diags)
    assert managed.transition(Transition.TRANSITION_CONFIGURE, COMPILE_S)
    assert managed.state() == "inactive" and managed.node.filter is not None
    managed.spin_until(lambda: managed.pub_nominal.get_subscription_count() >= 1, what="nominal discovery")
    # transient_local: the map published before the filter existed has arrived, never re-published.
    rt = managed.node.runtime
    managed.spin_until(lambda: rt.inputs["obstacles"].stamp is not None, what="late-joined static obstacles")
    np.testing.assert_allclose(rt.inputs["obstacles"].value, OBSTACLE, atol=1e-6)
    managed.feed_state()                    # state_qos best_effort: a best-effort publisher is received
    managed.nominal(expect_cmd=False)
    managed.spin_until(lambda: any("inactive" in d.message for d in managed.diags[n_diag:]),
                       what="'inactive' diagnostics")
    managed.only_the_later_answer()


def test_default_reliable_subscription_does_not_match_a_best_effort_publisher(managed):
    # nominal_qos is reliable (the default): DDS pairs a reliable reader only with reliable writers.
    managed.to("inactive")
    managed.spin_until(lambda: managed.pub_nominal.get_subscription_count() >= 1, what="nominal discovery")
    managed.spin_for(0.3)
    assert managed.pub_nominal.get_subscription_count() == 1
    assert managed.pub_nominal_be.get_subscription_count() == 0


def test_activate_publishes_the_core_step(managed):
    managed.to("inactive")
    assert managed.transition(Transition.TRANSITION_ACTIVATE)
    assert managed.state() == "active"
    managed.spin_until(lambda: managed.node.runtime.inputs["obstacles"].stamp is not None, what="static obstacles")
    managed.feed_state()
    cmd = managed.nominal(expect_cmd=True)
    ref = _reference()
    assert np.linalg.norm(ref - U_NOM) > 0.1          # a real intervention
    np.testing.assert_allclose(cmd, ref, rtol=0, atol=1e-12)


def test_deactivate_stops_cmd(managed):
    managed.to("active")
    assert managed.transition(Transition.TRANSITION_DEACTIVATE)
    assert managed.state() == "inactive"
    n_diag = len(managed.diags)
    managed.nominal(expect_cmd=False)
    managed.spin_until(lambda: any("inactive" in d.message for d in managed.diags[n_diag:]), what="inactive")
    d = next(d for d in managed.diags[n_diag:] if "inactive" in d.message)
    assert (d.level[0] if isinstance(d.level, bytes) else int(d.level)) == 1       # WARN
    assert {kv.key: kv.value for kv in d.values}["active"] == "False"
    managed.only_the_later_answer()                   # active again: only the later nominal is answered


def test_cleanup_then_reconfigure_with_a_new_value(managed):
    managed.to("inactive")
    assert managed.transition(Transition.TRANSITION_CLEANUP)
    assert managed.state() == "unconfigured" and managed.node.filter is None
    managed.spin_until(lambda: managed.pub_nominal.get_subscription_count() == 0, what="subscriptions gone")
    try:
        # Unconfigured: any parameter may change (configure validates); here a structural-free one.
        assert managed.node.set_parameters([Parameter("alpha", value=0.5)])[0].successful
        assert managed.transition(Transition.TRANSITION_CONFIGURE, COMPILE_S)
        assert managed.transition(Transition.TRANSITION_ACTIVATE)
        managed.spin_until(lambda: managed.pub_nominal.get_subscription_count() >= 1, what="nominal discovery")
        managed.spin_until(lambda: managed.node.runtime.inputs["obstacles"].stamp is not None,
                           what="static obstacles")
        managed.feed_state()
        cmd = managed.nominal(expect_cmd=True)
        assert np.linalg.norm(_reference(alpha=0.5) - _reference()) > 1e-3      # alpha changes the answer
        np.testing.assert_allclose(cmd, _reference(alpha=0.5), rtol=0, atol=1e-12)
    finally:
        managed.to("unconfigured")
        managed.node.set_parameters([Parameter("alpha", value=SHIPPED_ALPHA)])


def test_bad_parameter_fails_configure_and_stays_unconfigured(managed):
    managed.to("unconfigured")
    try:
        # a value its own range refuses is refused when set, with the reason (parameters.py)
        (res,) = managed.node.set_parameters([Parameter("alpha", value=-1.0)])
        assert not res.successful and "alpha" in res.reason and "range" in res.reason
        # one that only the whole configuration refuses (alpha dt > 1 with the sampled condition) fails configure
        assert managed.node.set_parameters([Parameter("alpha", value=50.0)])[0].successful
        assert not managed.transition(Transition.TRANSITION_CONFIGURE, COMPILE_S)
        assert managed.state() == "unconfigured" and managed.node.filter is None
        assert managed.node.last_error.startswith("alpha")
    finally:
        managed.node.set_parameters([Parameter("alpha", value=SHIPPED_ALPHA)])


def test_bad_parameter_file_fails_configure_without_a_crash(ros_isolation, tmp_path, capfd):
    bad = tmp_path / "bad.yaml"
    bad.write_text(DI_CONFIG.read_text().replace("alpha: 1.0 ", "alpha: -1.0 "))
    assert "alpha: -1.0" in bad.read_text()
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LifecycleSafetyFilterNode(parameter_overrides=_overrides(bad, lifecycle=True), namespace="lc_bad",
                                         context=context)
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node._state_machine.current_state[1] == "unconfigured"
        assert "alpha" in node.last_error
        assert "configure failed: alpha" in capfd.readouterr().err
        assert node.trigger_shutdown() == TransitionCallbackReturn.SUCCESS
        assert node._state_machine.current_state[1] == "finalized"
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_shutdown_from_unconfigured(managed):
    managed.to("unconfigured")
    assert managed.transition(Transition.TRANSITION_UNCONFIGURED_SHUTDOWN)
    assert managed.state() == "finalized"


@pytest.mark.parametrize("changes, key", [
    ({"obstacles_durability": "latched"}, "obstacles_durability: unknown 'latched'"),
    ({"obstacles_durability": "transient_local", "obstacles_qos": "best_effort"},
     "obstacles_durability: transient_local needs obstacles_qos reliable"),
    ({"sensing_range": -2.0}, "sensing_range: must be >= 0"),
])
def test_bad_node_parameters_fail_configure(ros_isolation, changes, key):
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = LifecycleSafetyFilterNode(parameter_overrides=_overrides(lifecycle=True, **changes),
                                         namespace="lc_bad", context=context)
        assert node.trigger_configure() == TransitionCallbackReturn.FAILURE
        assert node.last_error.startswith(key) and node.filter is None
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)


def test_main_starts_the_managed_node_and_survives_a_failed_configure(ros_isolation):
    """``safety_filter -p lifecycle:=true`` as a process: unconfigured at start, a bad alpha fails
    configure (logged with the key), the process keeps serving, and Ctrl-C ends it with code 0."""
    env = dict(os.environ, PYTHONUNBUFFERED="1")
    proc = subprocess.Popen([sys.executable, "-m", "plcbf_ros.nodes.safety_filter", "--ros-args", "--params-file",
                             str(DI_CONFIG), "-p", "lifecycle:=true", "-p", "alpha:=-1.0", "-r", "__ns:=/lc_proc"],
                            cwd=REPO, env=env, stdout=subprocess.PIPE, stderr=subprocess.STDOUT, text=True)
    context = rclpy.Context()
    rclpy.init(context=context)
    try:
        node = rclpy.create_node("lifecycle_proc_client", context=context)
        ex = SingleThreadedExecutor(context=context)
        ex.add_node(node)
        change = node.create_client(ChangeState, "/lc_proc/safety_filter/change_state")
        get = node.create_client(GetState, "/lc_proc/safety_filter/get_state")

        def call(client, request):
            deadline = time.monotonic() + 60.0
            while not client.service_is_ready():
                assert time.monotonic() < deadline and proc.poll() is None, "no lifecycle services"
                ex.spin_once(timeout_sec=0.05)
            fut = client.call_async(request)
            while not fut.done():
                assert time.monotonic() < deadline, "no answer"
                ex.spin_once(timeout_sec=0.05)
            return fut.result()

        assert call(get, GetState.Request()).current_state.label == "unconfigured"
        req = ChangeState.Request(transition=Transition(id=Transition.TRANSITION_CONFIGURE))
        assert not call(change, req).success
        assert call(get, GetState.Request()).current_state.label == "unconfigured"
        assert proc.poll() is None
        node.destroy_node()
    finally:
        rclpy.try_shutdown(context=context)
        proc.send_signal(signal.SIGINT)
        out = proc.communicate(timeout=30)[0]
    assert proc.returncode == 0, out
    assert "configure failed: alpha: must be > 0" in out and "Traceback" not in out, out
