"""In-process MCAP recorder node: subscribes raw (serialized) messages and writes them to a bag.

Each topic becomes a channel at its first message, with the QoS its publishers offer stored as
rosbag2 does (channel metadata ``offered_qos_profiles``, YAML); topics that never published get a
channel without QoS when the recorder closes.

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

from .bag import BagWriter, qos_yaml, ros_type_name


STARTUP_SKIP = 20     # filtered commands excluded from e2e latency at start-up


class Recorder(Node):
    """Record ``topics`` ({name: message class}) into ``path``.

    Attributes:
      received / written: per-topic counts (equal unless the writer failed).
      e2e_ms: nominal -> cmd latencies (ms) from the middleware's source/receive timestamps, for
        the commands that passed the nominal unchanged (paired by value, see _pair).
      startup_unanswered: nominals received before the first cmd that got no answer.

    Subscriptions are reliable, depth 200; ``qos_overrides`` ({topic: QoSProfile}) sets others (a
    best-effort subscription for best-effort publishers such as sensor drivers). :meth:`subscribe`
    adds a topic later (plcbf-record, once a publisher appears). ``compression`` and ``chunk_size``
    go to the :class:`BagWriter`; a path it cannot write raises BagError before the node exists
    (in ``context``, default rclpy's global one).
    """

    def __init__(self, path, topics: dict, *, nominal_topic="nominal_cmd", cmd_topic="cmd", on_message=None,
                 qos_overrides=None, compression=None, chunk_size=1 << 20, node_name="plcbf_recorder", context=None):
        self.bag = BagWriter(path, compression=compression, chunk_size=chunk_size)
        try:
            super().__init__(node_name, context=context)
        except Exception:
            self.bag.close()
            raise
        self.received = collections.Counter()
        self.errors = []
        self.e2e_ms = []
        self._pending = collections.deque()
        self.startup_unanswered = 0
        self._nominal, self._cmd = nominal_topic, cmd_topic
        self._types = topics
        self._on_message = on_message
        self._classes = {}       # resolved topic -> message class; each becomes a channel at its first message
        for topic, cls in topics.items():
            self.subscribe(topic, cls, (qos_overrides or {}).get(topic))

    def subscribe(self, topic: str, cls, qos=None) -> str:
        """Record ``topic`` (messages of class ``cls``) from now on; ``qos`` defaults to reliable, depth 200.
        Returns the resolved topic name (the bag's channel topic)."""
        if qos is None:
            qos = QoSProfile(history=HistoryPolicy.KEEP_LAST, depth=200, reliability=ReliabilityPolicy.RELIABLE)
        resolved = self.resolve_topic_name(topic)
        self._classes[resolved] = cls
        self.create_subscription(cls, topic, self._callback(resolved, cls), qos, raw=True)
        return resolved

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
            if topic not in self.bag.counts:
                self._register(topic)
            self.bag.write(topic, data, self.get_clock().now().nanoseconds or time.time_ns())
        except Exception as exc:  # keep recording the other topics
            self.errors.append(f"{topic}: {exc!r}")
        name = topic.rsplit("/", 1)[-1]
        if name == self._nominal:
            self._pending.append((sent_ns, self._values(data, cls)))
        elif name == self._cmd:
            if self.received[topic] == 1:
                # Nominals sent before the filter matched the planner are never answered.
                self.startup_unanswered = max(0, len(self._pending) - 1)
            self._pair(self._values(data, cls), sent_ns, recv_ns, self.received[topic])
        if self._on_message is not None:
            self._on_message(topic, lambda: deserialize_message(data, cls))

    @staticmethod
    def _values(data: bytes, cls):
        try:
            return tuple(deserialize_message(data, cls).data)
        except Exception:  # not a Float64MultiArray: no value pairing
            return None

    def _pair(self, cmd_values, sent_ns: int, recv_ns: int, n_cmd: int):
        """Latency of this cmd from the nominal it answers.

        An unmodified command (no intervention) is paired by value with the newest pending nominal
        equal to it; a modified one has no sure partner and gives no sample. Either way, pending
        nominals sent before this command are then settled (the filter answers in order), so one
        unanswered nominal never shifts the pairing of all later ones.
        """
        match = None
        if cmd_values is not None:
            for sent, values in reversed(self._pending):
                if sent <= sent_ns and values == cmd_values:
                    match = sent
                    break
        while self._pending and self._pending[0][0] <= sent_ns:
            self._pending.popleft()
        # The first answers can come from the filter's subscription queue (nominals sent while
        # it was still matching the planner): keep them out of the latency statistics.
        if match is not None and n_cmd > STARTUP_SKIP:
            self.e2e_ms.append((recv_ns - match) * 1e-6)

    @property
    def missed(self) -> int:
        """Nominal commands (after start-up) that got no filtered command."""
        return max(0, self.received[self.resolve_topic_name(self._nominal)] - self.startup_unanswered
                   - self.received[self.resolve_topic_name(self._cmd)])

    @property
    def written(self):
        return dict(self.bag.counts)

    def _register(self, topic: str) -> None:
        """The topic's channel, with its publishers' QoS as rosbag2 records it (offered_qos_profiles)."""
        try:
            qos = qos_yaml([info.qos_profile for info in self.get_publishers_info_by_topic(topic)])
        except Exception:  # graph query failed: record without QoS rather than lose messages
            qos = None
        self.bag.add_topic(topic, ros_type_name(self._classes[topic]), qos=qos or None)

    def close(self):
        for topic, cls in self._classes.items():     # topics that never published still get a channel
            if topic not in self.bag.counts:
                self.bag.add_topic(topic, ros_type_name(cls))
        self.bag.close()
