"""In-process MCAP recorder node: subscribes raw (serialized) messages and writes them to a bag.

Also measures end-to-end latency of the filter hop: each nominal_cmd receipt is paired, in order,
with the next cmd receipt (the filter publishes exactly one cmd per nominal command); latency is
the cmd's middleware receive time minus the nominal's source (publish) time.
"""
from __future__ import annotations

import collections
import time

from rclpy.node import Node
from rclpy.qos import HistoryPolicy, QoSProfile, ReliabilityPolicy
from rclpy.serialization import deserialize_message

from .bag import BagWriter, ros_type_name


STARTUP_SKIP = 20     # filtered commands excluded from e2e latency at start-up


class Recorder(Node):
    """Record ``topics`` ({name: message class}) into ``path``.

    Attributes:
      received / written: per-topic counts (equal unless the writer failed).
      e2e_ms: nominal -> cmd latencies (ms) measured at this node.
      startup_unanswered: nominals received before the first cmd that got no answer.
    """

    def __init__(self, path, topics: dict, nominal_topic="nominal_cmd", cmd_topic="cmd", on_message=None):
        super().__init__("plcbf_recorder")
        self.bag = BagWriter(path)
        self.received = collections.Counter()
        self.errors = []
        self.e2e_ms = []
        self._pending = collections.deque()
        self.startup_unanswered = 0
        self._nominal, self._cmd = nominal_topic, cmd_topic
        self._types = topics
        self._on_message = on_message
        qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE)
        for topic, cls in topics.items():
            resolved = self.resolve_topic_name(topic)
            self.bag.add_topic(resolved, ros_type_name(cls))
            self.create_subscription(cls, topic, self._callback(resolved, cls), qos, raw=True)

    def _callback(self, topic, cls):
        def on_message(data, info):      # two arguments: rclpy passes the MessageInfo too
            self._on(topic, cls, data, info)
        return on_message

    def _on(self, topic, cls, data: bytes, info):
        # Middleware timestamps (ns, system clock): independent of this node's callback latency.
        sent_ns = info.get("source_timestamp", 0) if isinstance(info, dict) else 0
        recv_ns = info.get("received_timestamp", 0) if isinstance(info, dict) else 0
        self.received[topic] += 1
        try:
            self.bag.write(topic, data, self.get_clock().now().nanoseconds or time.time_ns())
        except Exception as exc:  # keep recording the other topics
            self.errors.append(f"{topic}: {exc!r}")
        name = topic.rsplit("/", 1)[-1]
        if name == self._nominal:
            self._pending.append(sent_ns)
        elif name == self._cmd:
            if self.received[topic] == 1:
                # Nominals sent before the filter matched the planner are never answered: count them
                # apart and pair from the nominal this first cmd answers.
                self.startup_unanswered = max(0, len(self._pending) - 1)
                while len(self._pending) > 1:
                    self._pending.popleft()
            if self._pending:
                latency = (recv_ns - self._pending.popleft()) * 1e-6
                # The first answers can come from the filter's subscription queue (nominals sent while
                # it was still matching the planner): keep them out of the latency statistics.
                if self.received[topic] > STARTUP_SKIP:
                    self.e2e_ms.append(latency)
        if self._on_message is not None:
            self._on_message(topic, lambda: deserialize_message(data, cls))

    @property
    def missed(self) -> int:
        """Nominal commands (after start-up) that got no filtered command."""
        return max(0, self.received[self.resolve_topic_name(self._nominal)] - self.startup_unanswered
                   - self.received[self.resolve_topic_name(self._cmd)])

    @property
    def written(self):
        return dict(self.bag.counts)

    def close(self):
        self.bag.close()
