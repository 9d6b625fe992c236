"""The lean spin loop (nodes/lean_spin.py): priority order, newest-only inputs, timers, deferred work.

Each test has its own rclpy Context, so shutting it down never touches other test modules.
"""
import threading
import time

import pytest

import rclpy

from std_msgs.msg import Float64  # noqa: E402

from plcbf_ros.nodes.lean_spin import LeanSpinner  # noqa: E402


def _wait_matched(*pubs, timeout=10.0):
    deadline = time.monotonic() + timeout
    while not all(p.get_subscription_count() >= 1 for p in pubs):
        assert time.monotonic() < deadline, "discovery timed out"
        time.sleep(0.01)


def _wait_queued(context, subs, timeout=30.0):
    """Until every subscription has a message waiting, without taking any (a hang bound only). Within one
    Context the middleware queues a message before publish() returns, so this returns at once."""
    from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy

    ws = _rclpy.WaitSet(len(subs), 0, 0, 0, 0, 0, context.handle)
    deadline = time.monotonic() + timeout
    while True:
        ws.clear_entities()
        for s in subs:
            ws.add_subscription(s.handle)
        ws.wait(100_000_000)
        if all(s.handle.pointer in ws.get_ready_entities("subscription") for s in subs):
            return
        assert time.monotonic() < deadline, "messages never reached the queues"
        time.sleep(0.001)


def test_inputs_first_newest_only_then_every_command_in_order(ctx):
    node = rclpy.create_node("lean_under_test", context=ctx)
    helper = rclpy.create_node("lean_helper", context=ctx)
    calls = []
    sub_cmd = node.create_subscription(Float64, "cmd_in", lambda m: calls.append(("cmd", m.data)), 10)
    sub_inp = node.create_subscription(Float64, "input", lambda m: calls.append(("input", m.data)), 10)
    spinner = LeanSpinner(node, {sub_inp: (1, True), sub_cmd: (2, False)})
    pub_cmd = helper.create_publisher(Float64, "cmd_in", 10)
    pub_inp = helper.create_publisher(Float64, "input", 10)
    _wait_matched(pub_cmd, pub_inp)
    pub_cmd.publish(Float64(data=1.0))          # commands published before the inputs...
    pub_cmd.publish(Float64(data=2.0))
    for v in (10.0, 11.0, 12.0):
        pub_inp.publish(Float64(data=v))
    _wait_queued(ctx, [sub_cmd, sub_inp])
    assert spinner.spin_once(int(1e9))
    # ...still see the newest input first, then every command in order
    assert calls == [("input", 12.0), ("cmd", 1.0), ("cmd", 2.0)], calls
    assert spinner.calls == 3
    spinner.destroy()
    node.destroy_node()
    helper.destroy_node()


def test_timers_are_served_and_shutdown_ends_spin(ctx):
    """Ten ticks of a 20 ms timer, none early (the k-th not before k periods): counts, not a speed."""
    period, n = 0.02, 10
    node = rclpy.create_node("lean_timer", context=ctx)
    ticks = []
    t_created = time.monotonic()
    node.create_timer(period, lambda: ticks.append(time.monotonic()))
    spinner = LeanSpinner(node, wake_period_s=0.05)
    thread = threading.Thread(target=spinner.spin, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0                   # bounds a hang only
    while len(ticks) < n and time.monotonic() < deadline:
        time.sleep(0.01)
    rclpy.shutdown(context=ctx)
    thread.join(5.0)
    assert not thread.is_alive(), "spin() did not return after context shutdown"
    assert len(ticks) >= n, len(ticks)
    assert all(t - t_created >= k * period - 1e-3 for k, t in enumerate(ticks, start=1)), \
        [round(t - t_created, 4) for t in ticks]
    node.destroy_node()


class _DeferringNode:
    """Mixin state of a node with deferred work, as the safety filter has for its diagnostics."""

    def __init__(self):
        self.pending, self.log = [], []

    def lean_pending(self):
        return bool(self.pending)

    def lean_idle(self):
        while self.pending:
            self.log.append(("idle", self.pending.pop(0), time.monotonic()))


def test_deferred_work_runs_when_no_input_waits(ctx):
    node = rclpy.create_node("lean_deferring", context=ctx)
    helper = rclpy.create_node("lean_deferring_helper", context=ctx)
    state = _DeferringNode()
    node.lean_pending, node.lean_idle = state.lean_pending, state.lean_idle

    def on_cmd(msg):
        state.log.append(("cmd", msg.data, time.monotonic()))
        state.pending.append(msg.data)

    node.create_subscription(Float64, "cmd_in", on_cmd, 10)
    spinner = LeanSpinner(node, idle_delay_s=0.01)
    pub = helper.create_publisher(Float64, "cmd_in", 10)
    _wait_matched(pub)
    thread = threading.Thread(target=spinner.spin, daemon=True)
    thread.start()
    deadline = time.monotonic() + 30.0                   # bounds a hang only
    for i, v in enumerate((1.0, 2.0, 3.0)):
        pub.publish(Float64(data=v))
        while len(state.log) < 2 * (i + 1) and time.monotonic() < deadline:   # its deferred work done
            time.sleep(0.005)
    rclpy.shutdown(context=ctx)
    thread.join(2.0)
    kinds = [(k, v) for k, v, _ in state.log]
    assert kinds == [("cmd", 1.0), ("idle", 1.0), ("cmd", 2.0), ("idle", 2.0), ("cmd", 3.0), ("idle", 3.0)], kinds
    for (_, _, t_cmd), (_, _, t_idle) in zip(state.log[::2], state.log[1::2]):
        assert t_idle - t_cmd >= 0.009            # the deferral: nothing else arrived for idle_delay_s
    node.destroy_node()
    helper.destroy_node()


def test_clients_are_refused(ctx):
    from rcl_interfaces.srv import GetParameters

    node = rclpy.create_node("lean_client", context=ctx)
    node.create_client(GetParameters, "somewhere/get_parameters")
    with pytest.raises(RuntimeError, match="service clients"):
        LeanSpinner(node).spin_once(0)
    node.destroy_node()


def test_a_shutdown_that_breaks_the_wait_ends_spin_and_other_errors_propagate(ctx, monkeypatch):
    """A SIGINT between the loop's check and its wait: the context is shut down and rclpy raises RCLError
    ("the given context is not valid"); spin() must return, as on any shutdown. With the context still
    valid the same error is a bug and propagates."""
    node = rclpy.create_node("lean_shutdown_race", context=ctx)
    spinner = LeanSpinner(node)

    def broken(timeout_ns=None):
        raise RuntimeError("failed to initialize wait set: the given context is not valid")

    monkeypatch.setattr(spinner, "spin_once", broken)
    with pytest.raises(RuntimeError, match="context is not valid"):
        spinner.spin()                        # the context is fine: a real error
    rclpy.shutdown(context=ctx)
    spinner.spin()                            # shut down: returns
    node.destroy_node()
