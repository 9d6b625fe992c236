"""A lean single-node spin loop for the latency-critical safety filter.

rclpy's SingleThreadedExecutor rebuilds a wait set, enters a context manager per entity and wraps
every callback in a Task on each wake-up; on this 2-core machine that Python work was the tail of
the filter node's added latency (bench/ros_latency.py). This loop keeps one wait set for the
node's entities, takes messages directly and calls the callbacks in a fixed priority order:

* subscriptions marked ``latest`` deliver only the newest queued message (a perception input or
  a nominal command that has been overtaken by a newer one is never worth processing), the
  others deliver every message in order;
* on one wake-up, lower ``priority`` numbers run first, so the state/obstacles/friction that
  arrived together with a nominal command are applied before that command is filtered;
* timers, services (parameter services) and waitables (QoS event handlers) are served as rclpy's
  executor serves them.

Deferred work: a node may expose ``lean_pending() -> bool`` and ``lean_idle()``; while work is
pending the loop waits at most ``idle_delay_s`` for more input and runs ``lean_idle()`` when
nothing arrived (or once the work is ``max_defer_s`` old). The safety filter publishes its command
at once and its diagnostics and markers this way, so the process that consumes the command is
not competing with diagnostics serialisation for the CPU at the moment the command lands.

Unreadable messages: a publisher killed while it wrote a message into the shared-memory transport can
leave a sample that rclpy cannot convert (its ``take_message`` raises RuntimeError "Unable to convert
call argument '0' ..."). That sample is consumed and skipped: ``take_errors`` counts them and the node's
``lean_take_error(subscription, exc)``, if it has one, is told; the loop goes on (it took the filter
down before).

It spins exactly one node in the calling thread, stops on Ctrl-C (rclpy's SIGINT guard
condition) and on context shutdown, and rebuilds the wait set when the node's entities change.
"""
from __future__ import annotations

import inspect

from rclpy.impl.implementation_singleton import rclpy_implementation as _rclpy
from rclpy.signals import SignalHandlerGuardCondition
from rclpy.subscription import Subscription

DEFAULT_PRIORITY = 0     # unlisted subscriptions (e.g. /clock) run before the listed ones


def _run(result):
    """Drive a coroutine returned by a callback (waitables, async callbacks) to completion."""
    if inspect.iscoroutine(result):
        try:
            while True:
                result.send(None)
        except StopIteration:
            pass


class LeanSpinner:
    """Spin one node with a persistent wait set.

    ``policy`` maps a Subscription to ``(priority, latest)``; subscriptions not in it get
    ``(DEFAULT_PRIORITY, False)`` (every message, in order).
    """

    def __init__(self, node, policy: dict | None = None, wake_period_s: float = 0.1,
                 idle_delay_s: float = 0.002, max_defer_s: float = 0.05):
        self.node = node
        self.context = node.context
        self.policy = dict(policy or {})
        self.timeout_ns = int(wake_period_s * 1e9)
        self.idle_delay_ns = int(idle_delay_s * 1e9)
        self.max_defer_s = max_defer_s
        self._pending = getattr(node, "lean_pending", None)
        self._take_error = getattr(node, "lean_take_error", None)
        self.take_errors = 0
        self._idle = getattr(node, "lean_idle", None)
        self._sigint = SignalHandlerGuardCondition(self.context)
        self._layout = None
        self._wait_set = None
        self.calls = 0

    def _entities(self):
        n = self.node
        return (tuple(n.subscriptions), tuple(n.timers), tuple(n.services), tuple(n.guards), tuple(n.waitables),
                tuple(n.clients))

    def _rebuild(self, ents):
        subs, timers, services, guards, waitables, clients = ents
        if clients:
            raise RuntimeError("LeanSpinner does not serve service clients; use an rclpy executor")
        n_gc = len(guards) + 1
        n_sub, n_tmr, n_srv, n_ev = len(subs), len(timers), len(services), 0
        for w in waitables:
            c = w.get_num_entities()
            n_sub += c.num_subscriptions
            n_gc += c.num_guard_conditions
            n_tmr += c.num_timers
            n_srv += c.num_services
            n_ev += c.num_events
        self._wait_set = _rclpy.WaitSet(n_sub, n_gc, n_tmr, 0, n_srv, n_ev, self.context.handle)
        order = sorted(subs, key=lambda s: self.policy.get(s, (DEFAULT_PRIORITY, False))[0])
        self._subs = [(s, s.handle, self.policy.get(s, (DEFAULT_PRIORITY, False))[1],
                       s._callback_type is Subscription.CallbackType.WithMessageInfo) for s in order]
        self._ents = ents
        self._layout = tuple(len(e) for e in ents)

    def spin_once(self, timeout_ns: int | None = None) -> bool:
        """Wait for work and do all of it; returns False once the context is shut down.

        Raises KeyboardInterrupt on Ctrl-C. ``self.calls`` counts the callbacks run so far.
        """
        ents = self._entities()
        if self._wait_set is None or tuple(len(e) for e in ents) != self._layout or ents != self._ents:
            self._rebuild(ents)
        subs, timers, services, guards, waitables, _ = self._ents
        ws = self._wait_set
        ws.clear_entities()
        for _, handle, _, _ in self._subs:
            ws.add_subscription(handle)
        for t in timers:
            ws.add_timer(t.handle)
        for s in services:
            ws.add_service(s.handle)
        for g in guards:
            ws.add_guard_condition(g.handle)
        ws.add_guard_condition(self._sigint.handle)
        for w in waitables:
            w.add_to_wait_set(ws)
        ws.wait(self.timeout_ns if timeout_ns is None else timeout_ns)
        if not self.context.ok():
            return False
        ready_gc = ws.get_ready_entities("guard_condition")
        if self._sigint.handle.pointer in ready_gc:
            raise KeyboardInterrupt
        ready_subs = ws.get_ready_entities("subscription")
        if ready_subs:
            for sub, handle, latest, with_info in self._subs:
                if handle.pointer in ready_subs:
                    self._take_all(sub, handle, latest, with_info)
        ready_tmr = ws.get_ready_entities("timer")
        for t in timers:
            if t.handle.pointer in ready_tmr:
                t.handle.call_timer()
                self.calls += 1
                _run(t.callback())
        ready_srv = ws.get_ready_entities("service")
        for s in services:
            if s.handle.pointer in ready_srv:
                request, header = s.handle.service_take_request(s.srv_type.Request)
                if header is not None:
                    response = s.callback(request, s.srv_type.Response())
                    s.send_response(response, header)
        for g in guards:
            if g.handle.pointer in ready_gc and g.callback is not None:
                _run(g.callback())
        for w in waitables:
            if w.is_ready(ws):
                _run(w.execute(w.take_data()))
        return True

    def _take_all(self, sub, handle, latest: bool, with_info: bool):
        last = None
        while True:
            try:
                taken = self._take(sub, handle)
            except RuntimeError as exc:      # an unreadable sample (see the module docstring): skip it
                self.take_errors += 1
                if self._take_error is not None:
                    self._take_error(sub, exc)
                break                         # the wait set wakes again if more is queued
            if taken is None:
                break
            if latest:
                last = taken
            else:
                self._deliver(sub, taken, with_info)
        if last is not None:
            self._deliver(sub, last, with_info)

    @staticmethod
    def _take(sub, handle):
        return handle.take_message(sub.msg_type, sub.raw)

    def _deliver(self, sub, taken, with_info: bool):
        self.calls += 1
        _run(sub.callback(*taken) if with_info else sub.callback(taken[0]))

    def spin(self) -> None:
        import time

        since = None
        while True:
            pending = self._pending is not None and self._pending()
            if pending and since is None:
                since = time.monotonic()
            before = self.calls
            try:
                if not self.spin_once(self.idle_delay_ns if pending else None):
                    break
            except RuntimeError:
                if self.context.ok():
                    raise
                break                   # shut down while waiting (rclpy: "the given context is not valid")
            if pending and (self.calls == before or time.monotonic() - since > self.max_defer_s):
                self._idle()
                since = None

    def destroy(self) -> None:
        self._sigint.destroy()
