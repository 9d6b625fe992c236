"""A running node's parameters, read over its standard parameter services, as the bag's run-metadata record.

The record named RUN_METADATA is what ``plcbf-replay`` reads to rebuild the filter of a recorded run
(plcbf_ros.replay.offline). ``plcbf-launch`` writes it from its params file (plcbf_ros.launch.metadata);
``plcbf-record`` writes it from the live safety_filter node: :class:`ParameterFetch` sends
``rcl_interfaces/srv/ListParameters`` then ``GetParameters`` to ``<node>/list_parameters`` and
``<node>/get_parameters`` without blocking (the recorder's executor completes the futures), and
:func:`filter_parameters` turns the answer into the same JSON block as the launcher's: every parameter
with a value except rclpy's own, dotted names nested (``model_params.a_max``), a ``library_file``
inlined as ``library`` so the bag stands on its own.
"""
from __future__ import annotations

import json
import time
from typing import Callable, Optional

RUN_METADATA = "plcbf_ros.run"     # the MCAP metadata record that plcbf-replay reads
RECORDER = "plcbf-record"          # the record's ``source`` when plcbf-record wrote it
RESEND_S = 2.0                     # a request unanswered this long is sent again (the node may have restarted)


def inline_library(params: dict, base_dir=None) -> Optional[str]:
    """Replace ``library_file`` by the library itself (``library``), resolved from ``base_dir`` (else as
    config.resolve_path does). Returns None, or why it stayed a file name (not found here: replay then
    has to find it)."""
    from ..config import ConfigError, load_library_entries, resolve_path

    if "library_file" not in params or "library" in params:
        return None
    try:
        params["library"] = load_library_entries(resolve_path(params["library_file"], base_dir))
    except ConfigError as exc:
        return str(exc)
    del params["library_file"]
    return None


def filter_parameters(values: dict) -> dict:
    """{name: value} of a node's parameters -> the parameter block of its params file: rclpy's own and
    unset ones left out, dotted names nested (as nodes/common.py parameters_as_dict does on the node)."""
    from ..parameters import RCLPY_OWN

    out: dict = {}
    for name in sorted(values):
        value = values[name]
        if name in RCLPY_OWN or value is None:
            continue
        *parents, last = name.split(".")
        d = out
        for p in parents:
            d = d.setdefault(p, {})
        d[last] = value
    return out


def record_of(node_fqn: str, block: dict) -> dict:
    """The RUN_METADATA record of a live node's parameter block (library already inlined or not)."""
    return {"source": RECORDER, "node": node_fqn, "model": str(block.get("model", "")),
            "filter_parameters": json.dumps(block)}


def node_fqn(node, name: str) -> str:
    """The fully qualified name of node ``name`` seen from ``node`` (relative: in its namespace)."""
    if name.startswith("/"):
        return name
    ns = node.get_namespace().rstrip("/")
    return f"{ns}/{name}"


class ParameterFetch:
    """Reads the parameters of node ``fqn`` through its parameter services, without blocking.

    Call :meth:`poll` from the spin loop (the executor that spins ``node`` completes the requests): once
    the node is in the graph and its services are ready it sends ListParameters (every name, recursive),
    then GetParameters of those names; a request unanswered for RESEND_S is sent again. ``values``
    ({name: python value}) is set when both answered, and ``on_done(values)`` is called once.
    """

    def __init__(self, node, fqn: str, on_done: Optional[Callable[[dict], None]] = None,
                 clock: Callable[[], float] = time.monotonic):
        from rcl_interfaces.srv import GetParameters, ListParameters

        self.node, self.fqn, self.on_done, self.clock = node, fqn, on_done, clock
        self._list = node.create_client(ListParameters, f"{fqn}/list_parameters")
        self._get = node.create_client(GetParameters, f"{fqn}/get_parameters")
        self._types = ListParameters, GetParameters
        self.values: Optional[dict] = None
        self.seen_at: Optional[float] = None       # when the node was first seen in the graph
        self.requests = 0                           # requests sent (resends included)
        self._pending = None                        # (client, future, sent at, names or None)

    @property
    def done(self) -> bool:
        return self.values is not None

    @property
    def busy(self) -> bool:
        """A request is waiting for its answer (poll it every loop, not only on the graph's cadence)."""
        return self._pending is not None

    def seen(self) -> bool:
        names = {node_fqn_of(n, ns) for n, ns in self.node.get_node_names_and_namespaces()}
        return self.fqn in names

    def poll(self) -> None:
        if self.done:
            return
        now = self.clock()
        if self.seen_at is None:
            if not self.seen():
                return
            self.seen_at = now
        if self._pending is not None:
            client, future, sent, names = self._pending
            if future.done():
                self._pending = None
                result = future.result()
                if result is None:                   # the call failed: ask again
                    self._send(names, now)
                elif names is None:
                    self._send(list(result.result.names), now)
                else:
                    self._finish(names, result.values)
                return
            if now - sent < RESEND_S:
                return
            client.remove_pending_request(future)
            self._pending = None
            self._send(names, now)
            return
        self._send(None, now)

    def _send(self, names, now: float) -> None:
        """ListParameters (``names`` None) or GetParameters of ``names``, once the service is ready."""
        list_type, get_type = self._types
        client = self._list if names is None else self._get
        if not client.service_is_ready():
            return
        if names is None:
            request = list_type.Request(prefixes=[], depth=list_type.Request.DEPTH_RECURSIVE)
        else:
            request = get_type.Request(names=names)
        self._pending = (client, client.call_async(request), now, names)
        self.requests += 1

    def _finish(self, names, values) -> None:
        from rclpy.parameter import parameter_value_to_python

        if len(values) != len(names):                # not this node's answer to these names: ask again
            self._send(None, self.clock())
            return
        self.values = {n: parameter_value_to_python(v) for n, v in zip(names, values)}
        if self.on_done is not None:
            self.on_done(self.values)

    def destroy(self) -> None:
        for client in (self._list, self._get):
            self.node.destroy_client(client)


def node_fqn_of(name: str, namespace: str) -> str:
    return f"{namespace.rstrip('/')}/{name}"
