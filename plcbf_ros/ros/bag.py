"""MCAP bags of ROS 2 messages, readable by ``ros2 bag play`` and Foxglove.

Files use the MCAP ``ros2`` profile: one schema per message type (name
``pkg/msg/Type``, encoding ``ros2msg``, data = the complete .msg definition as
rosbag2 records it) and one channel per topic with message encoding ``cdr``.
Messages are CDR bytes from ``rclpy.serialization.serialize_message``.

.msg files are looked up in the share/ directories of the packages: the ament
index (``AMENT_PREFIX_PATH``), ``<sys.prefix>/share`` (where the PyPI ROS
wheels install them in a virtualenv), the user data dir, and
``/opt/ros/jazzy/share``.

Crash safety: :meth:`BagWriter.flush` finishes the chunk in progress and hands the bytes to the
OS, so a writer killed after it leaves a file whose complete records hold every message written
before the flush. Such a file has no summary, footer or closing magic: the readers below refuse it
by default (a truncated file is reported, never silently read) and read it with ``recover=True``,
a streaming scan of the records up to the first one the file does not hold completely (see
:func:`recoverable_bytes`); a damaged record before that point is still an error.
"""

from __future__ import annotations

import functools
import os
import re
import struct
import sys
import sysconfig
from pathlib import Path
from typing import Dict, Iterable, Iterator, Optional, Tuple

from mcap import writer as _mcap_writer
from mcap.exceptions import EndOfFile
from mcap.opcode import Opcode
from mcap.reader import make_reader
from mcap.records import Channel, Message, Metadata, Schema
from mcap.stream_reader import StreamReader
from mcap.writer import CompressionType, Writer

SEPARATOR = "=" * 80
_PRIMITIVES = frozenset({
    "bool", "byte", "char", "float32", "float64", "int8", "uint8", "int16", "uint16",
    "int32", "uint32", "int64", "uint64", "string", "wstring"})
_NAME = r"[A-Za-z][A-Za-z0-9_]*"
_TYPE_RE = re.compile(rf"^({_NAME})(?:/({_NAME}))?(?:/({_NAME}))?$")
_ROS_DISTRO_SHARE = Path("/opt/ros/jazzy/share")


class BagError(Exception):
    """A bag cannot be written or read (corrupt/truncated file, unknown type, misuse)."""


# ------------------------------------------------------------------ definitions

def _share_dirs(package: str) -> list:
    """Candidate share/<package> directories, most specific first, deduplicated."""
    found = []
    try:
        from ament_index_python.packages import get_package_share_directory
        found.append(Path(get_package_share_directory(package)))
    except (ImportError, LookupError, OSError, ValueError):
        pass  # AMENT_PREFIX_PATH unset or package not indexed
    prefixes = [p for p in os.environ.get("AMENT_PREFIX_PATH", "").split(os.pathsep) if p]
    prefixes.append(sys.prefix)
    for scheme in (None, f"{os.name}_user"):
        try:
            prefixes.append(sysconfig.get_path("data", scheme) if scheme else
                            sysconfig.get_path("data"))
        except KeyError:
            pass
    found += [Path(p) / "share" / package for p in prefixes]
    found.append(_ROS_DISTRO_SHARE / package)
    unique = []
    for d in found:
        if d not in unique:
            unique.append(d)
    return unique


@functools.lru_cache(maxsize=None)
def _msg_text(package: str, name: str) -> Optional[str]:
    for share in _share_dirs(package):
        path = share / "msg" / f"{name}.msg"
        if path.is_file():
            return path.read_text(encoding="utf-8")
    return None


def _load(package: str, name: str) -> str:
    text = _msg_text(package, name)
    if text is None:
        dirs = ", ".join(str(d) for d in _share_dirs(package))
        raise BagError(f"no definition for {package}/msg/{name}: {name}.msg not found "
                       f"under msg/ of {dirs}")
    return text


def split_type(type_name: str) -> Tuple[str, str]:
    """('pkg', 'Type') from 'pkg/msg/Type' or 'pkg/Type'."""
    match = _TYPE_RE.match(type_name.strip())
    if not match or match.group(2) is None or (match.group(3) and match.group(2) != "msg"):
        raise BagError(f"not a message type name: {type_name!r} (expected pkg/msg/Type)")
    package, middle, last = match.groups()
    return package, last or middle


def normalize_type(type_name: str) -> str:
    """'pkg/msg/Type' for 'pkg/msg/Type' or 'pkg/Type'."""
    package, name = split_type(type_name)
    return f"{package}/msg/{name}"


def _dependencies(text: str, package: str) -> list:
    """Complex field types of a .msg text as (pkg, Type), declaration order, unique."""
    deps = []
    for line in text.splitlines():
        tokens = line.split()
        if not tokens or tokens[0].startswith("#"):
            continue
        base = re.split(r"[\[<]", tokens[0], maxsplit=1)[0]  # drop [N], [<=N], <=N
        if base in _PRIMITIVES:
            continue
        parts = base.split("/")
        if len(parts) == 1:
            dep = (package, base)
            if base == "Header" and _msg_text(package, base) is None:
                dep = ("std_msgs", "Header")
        else:
            dep = split_type(base)
        if dep not in deps:
            deps.append(dep)
    return deps


@functools.lru_cache(maxsize=None)
def message_definition(type_name: str) -> str:
    """Complete ``ros2msg`` definition: the type's .msg text, then every dependency.

    Dependencies follow depth-first in declaration order, each once, each
    preceded by a line of 80 '=' and a line ``MSG: pkg/Type`` (the layout
    rosbag2 records and the MCAP ros2 profile specifies).
    """
    root = split_type(type_name)
    seen = {root}

    def expand(package: str, name: str) -> str:
        text = _load(package, name)
        pieces = [text]
        for dep in _dependencies(text, package):
            if dep in seen:
                continue
            seen.add(dep)
            pieces.append(f"\n{SEPARATOR}\nMSG: {dep[0]}/{dep[1]}\n")
            pieces.append(expand(*dep))
        return "".join(pieces)

    return expand(*root)


def ros_type_name(msg) -> str:
    """'pkg/msg/Type' of an rclpy message instance or class."""
    cls = msg if isinstance(msg, type) else type(msg)
    parts = cls.__module__.split(".")
    if len(parts) < 2 or parts[1] != "msg" or not hasattr(cls, "get_fields_and_field_types"):
        raise BagError(f"{cls.__module__}.{cls.__name__} is not a ROS 2 message class")
    return f"{parts[0]}/msg/{cls.__name__}"


# ---------------------------------------------------------------------- writing

def _duration_yaml(ns: int) -> str:
    return f"sec: {int(ns) // 1_000_000_000}\n    nsec: {int(ns) % 1_000_000_000}"


def qos_yaml(profiles) -> str:
    """rosbag2's ``offered_qos_profiles`` text (YAML list, enum names in lower case, durations as
    sec/nsec) of the publishers' rclpy ``QoSProfile`` objects, e.g. from ``get_publishers_info_by_topic``."""
    items = []
    for q in profiles:
        def name(policy):
            return getattr(policy, "name", str(policy)).lower()
        items.append(
            f"- history: {name(q.history)}\n  depth: {int(q.depth)}\n  reliability: {name(q.reliability)}\n"
            f"  durability: {name(q.durability)}\n  deadline:\n    {_duration_yaml(q.deadline.nanoseconds)}\n"
            f"  lifespan:\n    {_duration_yaml(q.lifespan.nanoseconds)}\n  liveliness: {name(q.liveliness)}\n"
            f"  liveliness_lease_duration:\n    {_duration_yaml(q.liveliness_lease_duration.nanoseconds)}\n"
            f"  avoid_ros_namespace_conventions: {str(bool(q.avoid_ros_namespace_conventions)).lower()}")
    return "\n".join(items) + ("\n" if items else "")


def topic_qos(path, recover: bool = False) -> Dict[str, str]:
    """{topic: offered_qos_profiles text} of the channels that record one (``recover``: see read_bag)."""
    if recover and not _finished(path):
        channels = _Recovery(path).scan().channels.values()
    else:
        with _open(path) as stream:
            try:
                summary = make_reader(stream, validate_crcs=True).get_summary()
            except Exception as err:
                raise _corrupt(path, err) from err
        channels = summary.channels.values() if summary is not None else ()
    return {ch.topic: ch.metadata["offered_qos_profiles"] for ch in channels if "offered_qos_profiles" in ch.metadata}


def available_compression() -> str:
    """Best chunk compression the installed mcap supports: 'zstd', 'lz4' or 'none'."""
    if getattr(_mcap_writer, "zstandard", None) is not None:
        return "zstd"
    if getattr(_mcap_writer, "lz4", None) is not None:
        return "lz4"
    return "none"


_COMPRESSION = {"zstd": CompressionType.ZSTD, "lz4": CompressionType.LZ4,
                "none": CompressionType.NONE}


class BagWriter:
    """Write serialized ROS 2 messages to an MCAP file (``ros2`` profile).

    >>> with BagWriter("run.mcap") as bag:
    ...     bag.write_msg("/joint_states", msg, log_time_ns)

    ``compression``: 'zstd', 'lz4', 'none', or None for the best available. ``chunk_size``: the
    uncompressed bytes after which a chunk is finished and written (:meth:`flush` finishes one
    sooner). ``counts`` maps each topic to the number of messages written.
    """

    def __init__(self, path, compression: Optional[str] = None, chunk_size: int = 1 << 20):
        self.path = os.fspath(path)
        self.compression = compression or available_compression()
        if self.compression not in _COMPRESSION:
            raise BagError(f"unknown compression {self.compression!r}")
        self.counts: Dict[str, int] = {}
        self._topics: Dict[str, Tuple[str, int]] = {}  # topic -> (type, channel id)
        self._schemas: Dict[str, int] = {}
        self._sequence: Dict[str, int] = {}
        self._closed = False
        try:
            self._stream = open(self.path, "wb")
        except OSError as err:
            self._closed = True
            raise BagError(f"cannot write bag {self.path}: {err.strerror or err}") from err
        try:
            self._writer = Writer(self._stream, chunk_size=chunk_size,
                                  compression=_COMPRESSION[self.compression])
            self._writer.start(profile="ros2", library="plcbf_ros")
        except Exception as err:
            self._stream.close()
            self._closed = True
            raise BagError(f"cannot start MCAP writer for {self.path}: {err}") from err

    def _check_open(self) -> None:
        if self._closed:
            raise BagError(f"bag {self.path} is closed")

    def add_topic(self, topic: str, type_name: str, qos: Optional[str] = None,
                  definition: Optional[str] = None) -> int:
        """Register ``topic`` with message type ``type_name``; returns the channel id.

        ``qos``: the publisher's QoS as rosbag2 records it (YAML, see :func:`qos_yaml`), stored in the
        channel metadata as ``offered_qos_profiles``. ``definition``: the schema text (default: the
        installed .msg files). Registering the same topic again with the same type is a no-op.
        """
        self._check_open()
        type_name = normalize_type(type_name)
        if topic in self._topics:
            known, channel = self._topics[topic]
            if known != type_name:
                raise BagError(f"topic {topic} already registered as {known}, not {type_name}")
            return channel
        schema = self._schemas.get(type_name)
        if schema is None:
            data = (definition if definition is not None else message_definition(type_name)).encode("utf-8")
            schema = self._writer.register_schema(name=type_name, encoding="ros2msg", data=data)
            self._schemas[type_name] = schema
        channel = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=schema,
                                                metadata={} if qos is None else {"offered_qos_profiles": qos})
        self._topics[topic] = (type_name, channel)
        self.counts[topic] = 0
        self._sequence[topic] = 0
        return channel

    def write(self, topic: str, serialized: bytes, log_time_ns: int,
              publish_time_ns: Optional[int] = None) -> None:
        """Append one CDR-serialized message to a registered topic."""
        self._check_open()
        if topic not in self._topics:
            raise BagError(f"topic {topic} is not registered (call add_topic first)")
        log_time_ns = int(log_time_ns)
        publish_time_ns = log_time_ns if publish_time_ns is None else int(publish_time_ns)
        if log_time_ns < 0 or publish_time_ns < 0:
            raise ValueError("message times must be non-negative nanoseconds")
        channel = self._topics[topic][1]
        self._writer.add_message(channel_id=channel, log_time=log_time_ns,
                                 data=bytes(serialized), publish_time=publish_time_ns,
                                 sequence=self._sequence[topic])
        self._sequence[topic] = (self._sequence[topic] + 1) & 0xFFFFFFFF
        self.counts[topic] += 1

    def write_msg(self, topic: str, msg, log_time_ns: int,
                  publish_time_ns: Optional[int] = None) -> None:
        """Serialize an rclpy message and write it, registering the topic if needed."""
        from rclpy.serialization import serialize_message
        self.add_topic(topic, ros_type_name(msg))
        self.write(topic, serialize_message(msg), log_time_ns, publish_time_ns)

    def add_metadata(self, name: str, data: Dict[str, str]) -> None:
        """Add an MCAP metadata record (string key/values)."""
        self._check_open()
        self._writer.add_metadata(name, {str(k): str(v) for k, v in data.items()})

    def flush(self) -> bool:
        """Finish the chunk in progress and hand everything written so far to the OS.

        A process killed after this call leaves a file that ``read_bag(..., recover=True)`` reads
        through every message written before it (an OS crash or power loss would also need an
        fsync, which this does not do). Each call ends a chunk, so frequent calls cost compression.
        Returns False when the installed mcap ``Writer`` has no ``flush()``: then only the chunks
        that reached ``chunk_size`` are in the file.
        """
        self._check_open()
        finish_chunk = getattr(self._writer, "flush", None)
        if finish_chunk is not None:
            finish_chunk()
        self._stream.flush()
        return finish_chunk is not None

    def close(self) -> None:
        """Write the summary and close the file (idempotent)."""
        if self._closed:
            return
        self._closed = True
        try:
            self._writer.finish()
        finally:
            self._stream.close()

    def __enter__(self) -> "BagWriter":
        return self

    def __exit__(self, *exc) -> None:
        self.close()


# ---------------------------------------------------------------------- reading

_MAGIC = b"\x89MCAP0\r\n"
_RECOVER_HINT = "recover=True reads it up to its last complete chunk"


def _open(path, finished: bool = True) -> object:
    """Open an MCAP file, checking the magic bytes at its start and (``finished``) at its end."""
    try:
        stream = open(os.fspath(path), "rb")
    except OSError as err:
        raise BagError(f"cannot open bag {path}: {err}") from err
    try:
        head = stream.read(len(_MAGIC))
        size = stream.seek(0, os.SEEK_END)
        tail = b""
        if size >= 2 * len(_MAGIC):
            stream.seek(size - len(_MAGIC))
            tail = stream.read(len(_MAGIC))
        stream.seek(0)
    except OSError as err:
        stream.close()
        raise BagError(f"cannot read bag {path}: {err}") from err
    if size < len(_MAGIC):
        stream.close()
        raise BagError(f"{os.fspath(path)} is truncated ({size} bytes, no MCAP magic; "
                       "writer not closed?)")
    if head != _MAGIC:
        stream.close()
        raise BagError(f"{os.fspath(path)} is not an MCAP file (bad magic at start, "
                       f"{size} bytes)")
    if finished and tail != _MAGIC:
        stream.close()
        raise BagError(f"{os.fspath(path)} is truncated: no MCAP magic at the end "
                       f"({size} bytes; writer not closed or file cut short; {_RECOVER_HINT})")
    return stream


def _finished(path) -> bool:
    """Whether the file ends with the MCAP magic (its writer was closed)."""
    with _open(path, finished=False) as stream:
        size = stream.seek(0, os.SEEK_END)
        if size < 2 * len(_MAGIC):
            return False
        stream.seek(size - len(_MAGIC))
        return stream.read(len(_MAGIC)) == _MAGIC


def _corrupt(path, err: Exception) -> BagError:
    return BagError(f"{os.fspath(path)} is corrupt (unreadable MCAP): "
                    f"{type(err).__name__}: {err}")


def read_bag(path, topics: Optional[Iterable[str]] = None, recover: bool = False
             ) -> Iterator[Tuple[str, str, int, object]]:
    """Yield (topic, type_name, log_time_ns, decoded message) in log-time order.

    Messages are decoded with ``mcap_ros2`` from the schemas stored in the file
    (no ROS installation needed).  A truncated or corrupt file, a channel that
    is not ROS 2 (cdr + ros2msg), or a message its schema cannot decode raises
    :class:`BagError` naming the topic.

    ``recover=True`` also reads a file whose writer never closed it (killed
    recorder, see :meth:`BagWriter.flush`): the messages of its complete
    records, up to the first record the file holds only in part (they are
    sorted in memory by log time).  A finished file reads as without it;
    damage before the cut is still an error.
    """
    from mcap_ros2.decoder import DecoderFactory

    topics = list(topics) if topics is not None else None
    factory, decoders = DecoderFactory(), {}
    if recover and not _finished(path):
        found = sorted(_Recovery(path).messages(topics), key=lambda item: item[2].log_time)
        yield from _decoded(path, found, factory, decoders)
        return
    with _open(path) as stream:
        try:
            reader = make_reader(stream, validate_crcs=True)
            yield from _decoded(path, reader.iter_messages(topics=topics, log_time_order=True), factory, decoders)
        except BagError:
            raise
        except Exception as err:  # mcap/zstd/struct errors of a damaged file
            raise _corrupt(path, err) from err


def _decoded(path, found, factory, decoders):
    """(topic, type, log time, decoded message) of mcap (schema, channel, message) triples."""
    for schema, channel, message in found:
        decode = decoders.get(channel.id)
        if decode is None:
            decode = decoders[channel.id] = _decoder(path, factory, schema, channel)
        try:
            decoded = decode(message.data)
        except Exception as err:
            raise BagError(f"{os.fspath(path)}: a {channel.topic} message does not decode with its "
                           f"schema {schema.name} (schema mismatch?): {type(err).__name__}: {err}") from err
        yield channel.topic, schema.name if schema else "", message.log_time, decoded


def _decoder(path, factory, schema, channel):
    """The mcap_ros2 decoder of a channel, or BagError naming why it is not a ROS 2 channel."""
    what = (f"{os.fspath(path)}: topic {channel.topic} is not a ROS 2 channel (message encoding "
            f"{channel.message_encoding!r}, schema {getattr(schema, 'name', None)!r} encoded "
            f"{getattr(schema, 'encoding', None)!r}; expected 'cdr' and 'ros2msg')")
    try:
        decode = factory.decoder_for(channel.message_encoding, schema)
    except Exception as err:
        raise BagError(f"{os.fspath(path)}: the schema {schema.name} of {channel.topic} does not parse: "
                       f"{type(err).__name__}: {err}") from err
    if decode is None:
        raise BagError(what)
    return decode


def topic_types(path, recover: bool = False) -> Dict[str, str]:
    """{topic: schema name} of the file's channels (from the summary, else by scanning; ``recover``: see
    read_bag)."""
    if recover and not _finished(path):
        scan = _Recovery(path).scan()
        return {ch.topic: scan.schemas[ch.schema_id].name if ch.schema_id in scan.schemas else ""
                for ch in scan.channels.values()}
    with _open(path) as stream:
        try:
            reader = make_reader(stream, validate_crcs=True)
            summary = reader.get_summary()
            if summary is not None:
                return {ch.topic: (summary.schemas[ch.schema_id].name if ch.schema_id in summary.schemas else "")
                        for ch in summary.channels.values()}
            return {ch.topic: schema.name if schema else "" for schema, ch, _ in reader.iter_messages()}
        except Exception as err:
            raise _corrupt(path, err) from err


def copy_bag(src, dst, metadata: Optional[Dict[str, Dict[str, str]]] = None,
             drop_topics: Iterable[str] = (), recover: bool = False) -> Dict[str, int]:
    """Copy an MCAP file record for record (raw CDR bytes), optionally replacing metadata records
    (``{name: {key: value}}``, merged over the source's) and dropping topics; returns the counts written.
    For tests and for re-labelling a bag; the copy is written by this library. ``recover=True`` copies
    what read_bag(..., recover=True) reads of an unfinished file into a finished one (with a summary,
    so any MCAP reader opens it)."""
    if recover and not _finished(src):
        return _copy_recovered(src, dst, metadata, set(drop_topics))
    drop = set(drop_topics)
    records = read_metadata(src)
    records.update(metadata or {})
    with _open(src) as stream, BagWriter(dst) as out:
        try:
            reader = make_reader(stream, validate_crcs=True)
            for name, data in records.items():
                out.add_metadata(name, data)
            summary = reader.get_summary()
            for channel in (summary.channels.values() if summary is not None else ()):   # empty ones too
                if channel.topic not in drop and channel.schema_id in summary.schemas:
                    _copy_channel(out, summary.schemas[channel.schema_id], channel)
            for schema, channel, message in reader.iter_messages(log_time_order=True):
                if channel.topic in drop:
                    continue
                if channel.topic not in out.counts:
                    _copy_channel(out, schema, channel)
                out.write(channel.topic, message.data, message.log_time, message.publish_time)
        except BagError:
            raise
        except Exception as err:
            raise _corrupt(src, err) from err
        return dict(out.counts)


def _copy_recovered(src, dst, metadata, drop) -> Dict[str, int]:
    recovery = _Recovery(src)
    with BagWriter(dst) as out:
        for schema, channel, message in recovery.messages():
            if channel.topic in drop:
                continue
            if channel.topic not in out.counts:
                _copy_channel(out, schema, channel)
            out.write(channel.topic, message.data, message.log_time, message.publish_time)
        for channel in recovery.channels.values():          # channels without messages too
            if channel.topic not in drop and channel.topic not in out.counts and channel.schema_id in recovery.schemas:
                _copy_channel(out, recovery.schemas[channel.schema_id], channel)
        for name, data in {**recovery.metadata, **(metadata or {})}.items():
            out.add_metadata(name, data)
        return dict(out.counts)


def _copy_channel(out: BagWriter, schema, channel) -> None:
    out.add_topic(channel.topic, schema.name, qos=channel.metadata.get("offered_qos_profiles"),
                  definition=schema.data.decode("utf-8"))


def read_metadata(path, recover: bool = False) -> Dict[str, Dict[str, str]]:
    """The file's MCAP metadata records: {name: {key: value}} (the last record of a name wins;
    ``recover``: see read_bag)."""
    if recover and not _finished(path):
        return _Recovery(path).scan().metadata
    with _open(path) as stream:
        try:
            return {m.name: dict(m.metadata) for m in make_reader(stream, validate_crcs=True).iter_metadata()}
        except Exception as err:
            raise _corrupt(path, err) from err


def topic_counts(path, recover: bool = False) -> Dict[str, int]:
    """Messages per topic, from the file's statistics (or by scanning if absent; ``recover``: see
    read_bag, every channel of the complete records counted, also those without messages)."""
    if recover and not _finished(path):
        recovery = _Recovery(path)
        counts: Dict[str, int] = {}
        for _, channel, _ in recovery.messages():
            counts[channel.topic] = counts.get(channel.topic, 0) + 1
        return {**{ch.topic: 0 for ch in recovery.channels.values()}, **counts}
    with _open(path) as stream:
        try:
            reader = make_reader(stream, validate_crcs=True)
            summary = reader.get_summary()
            if summary is not None and summary.statistics is not None:
                counts = {ch.topic: 0 for ch in summary.channels.values()}
                for channel_id, n in summary.statistics.channel_message_counts.items():
                    counts[summary.channels[channel_id].topic] += n
                return counts
            counts = {}
            for _, channel, _ in reader.iter_messages(log_time_order=False):
                counts[channel.topic] = counts.get(channel.topic, 0) + 1
            return counts
        except Exception as err:
            raise _corrupt(path, err) from err


# ------------------------------------------------------------------- recovering

_RECORD_HEAD = struct.Struct("<BQ")          # opcode, record length
_OPCODES = frozenset(int(op) for op in Opcode)


def recoverable_bytes(path) -> Tuple[int, int]:
    """(bytes of the leading complete records, file size) of an MCAP file.

    The scan walks the record framing (opcode, length) from the start and stops after the Data
    End record or before the first record that runs past the end of the file: what the
    ``recover=True`` readers read. For a finished file the first number covers the data section.
    """
    with _open(path, finished=False) as stream:
        size = stream.seek(0, os.SEEK_END)
        return _complete_prefix(path, stream, size), size


def _complete_prefix(path, stream, size: int) -> int:
    pos = len(_MAGIC)
    while pos + _RECORD_HEAD.size <= size:
        stream.seek(pos)
        opcode, length = _RECORD_HEAD.unpack(stream.read(_RECORD_HEAD.size))
        if opcode not in _OPCODES and opcode < 0x80:      # 0x80-0xff: private records, allowed
            raise BagError(f"{os.fspath(path)} is corrupt: record opcode 0x{opcode:02x} at byte {pos} "
                           "is not an MCAP record (damage, not a truncation: not recovered)")
        if pos + _RECORD_HEAD.size + length > size:
            break                                          # the record being written when the writer stopped
        pos += _RECORD_HEAD.size + length
        if opcode == Opcode.DATA_END:
            break
    return pos


class _Prefix:
    """The first ``end`` bytes of a binary stream, as a readable stream (read() only)."""

    def __init__(self, stream, end: int):
        self._stream, self.left = stream, end

    def read(self, n: int = -1) -> bytes:
        n = self.left if n is None or n < 0 else min(n, self.left)
        data = self._stream.read(n)
        self.left -= len(data)
        return data


class _Recovery:
    """Streaming read of an unfinished MCAP file: the records before its first incomplete one.

    ``messages()`` yields (schema, channel, message) in file order with chunk CRCs checked and fills
    ``schemas``, ``channels`` (by id) and ``metadata`` (by name) as it goes; ``scan()`` runs it to the end.
    """

    def __init__(self, path):
        self.path = path
        self.schemas: Dict[int, Schema] = {}
        self.channels: Dict[int, Channel] = {}
        self.metadata: Dict[str, Dict[str, str]] = {}

    def scan(self) -> "_Recovery":
        for _ in self.messages():
            pass
        return self

    def messages(self, topics: Optional[Iterable[str]] = None):
        wanted = set(topics) if topics is not None else None
        for record in self._records():
            if isinstance(record, Schema):
                self.schemas[record.id] = record
            elif isinstance(record, Channel):
                if record.schema_id and record.schema_id not in self.schemas:
                    raise self._damaged(f"channel {record.topic} refers to schema {record.schema_id}, never defined")
                self.channels[record.id] = record
            elif isinstance(record, Metadata):
                self.metadata[record.name] = dict(record.metadata)
            elif isinstance(record, Message):
                channel = self.channels.get(record.channel_id)
                if channel is None:
                    raise self._damaged(f"a message of channel {record.channel_id}, never defined")
                if wanted is None or channel.topic in wanted:
                    yield self.schemas.get(channel.schema_id), channel, record

    def _records(self):
        with _open(self.path, finished=False) as stream:
            size = stream.seek(0, os.SEEK_END)
            prefix = _Prefix(stream, _complete_prefix(self.path, stream, size))
            stream.seek(0)
            records = StreamReader(prefix, validate_crcs=True).records
            while True:
                try:
                    record = next(records)
                except StopIteration:
                    return
                except EndOfFile as err:
                    if prefix.left == 0:       # the end of the complete records: done
                        return
                    raise _corrupt(self.path, err) from err
                except Exception as err:       # CRC mismatch, undecodable chunk: damage, not truncation
                    raise _corrupt(self.path, err) from err
                yield record

    def _damaged(self, what: str) -> BagError:
        return BagError(f"{os.fspath(self.path)} is corrupt (unreadable MCAP): {what}")
