"""MCAP helpers with raw CDR (docs/architecture.md#files, docs/architecture.md#mcap).

Writing: profile `ros2`, one schema per message type (encoding `ros2msg`, text from msg_codec.schema),
one channel per topic (message encoding `cdr`), zstd chunks, and an atomic file: everything goes to
`OUT.partial`, which is renamed to OUT only when the summary has been written, and removed on any
exception (Ctrl-C included). Reading: raw messages in file order, channel summary, metadata.

Also the safe 'pkg/msg/Type' -> class import used by every tool that meets type names from outside
(an MCAP schema, the ROS graph, the command line): the name is checked against a regex and only
`<pkg>.msg` is ever imported.
"""
from __future__ import annotations

import importlib
import os
import re
import time
from collections import Counter
from dataclasses import dataclass
from pathlib import Path
from typing import Iterable, Iterator

from mcap.writer import CompressionType, Writer

from replay.errors import ReplayError

_MSG_TYPE_RE = re.compile(r"^([a-z][a-z0-9_]*)/msg/([A-Z][A-Za-z0-9]*)$")


class McapIOError(ReplayError):
    """Root of this module's errors; the message names the file or type and what was expected."""


def msg_class(type_name: str) -> type:
    """'sensor_msgs/msg/CompressedImage' -> the rclpy message class. Only `<pkg>.msg` modules are imported."""
    m = _MSG_TYPE_RE.match(type_name or "")
    if m is None:
        raise McapIOError(f"message type {type_name!r}: expected 'package/msg/Type' "
                          f"(lower-case package, CamelCase type)")
    pkg, name = m.groups()
    try:
        module = importlib.import_module(f"{pkg}.msg")
    except ImportError as e:
        raise McapIOError(f"message type {type_name!r}: package {pkg!r} has no importable msg module ({e})") from e
    cls = getattr(module, name, None)
    if not isinstance(cls, type) or not hasattr(cls, "get_fields_and_field_types"):
        raise McapIOError(f"message type {type_name!r}: {pkg}.msg has no message class {name!r}")
    return cls


def message_stamp_ns(msg) -> int | None:
    """The stamp a message carries: header.stamp, or the first marker's for a MarkerArray (detections and
    GT have no top-level header, docs/architecture.md#topics-frames-and-stamps); None if it has neither."""
    header = getattr(msg, "header", None)
    if header is None:
        markers = getattr(msg, "markers", None)
        header = markers[0].header if markers else None
    if header is None or not hasattr(header, "stamp"):
        return None
    from msg_codec.camera import stamp_to_ns   # ROS message modules: loaded once a message is in hand
    return stamp_to_ns(header.stamp)


def exact_cdr(data: bytes, cls: type, msg=None) -> bytes:
    """The message's own CDR bytes from what a raw subscription delivered.

    RTPS pads an unfragmented DATA payload to a multiple of 4 bytes and Fast DDS 2.14 does not record the
    padding in the encapsulation options, so a raw subscription can get up to 3 extra zero bytes (seen on
    this machine: 37 B serialised -> 40 B received; fragmented samples, > 64 KB, arrive exact). A length that
    is not a multiple of 4 carries no padding; otherwise the exact length comes from a round trip
    (len(serialize_message(msg)) is exact, docs/architecture.md#cdr-serialisation). `msg`: the data already deserialised.
    """
    if len(data) % 4:
        return data
    from rclpy.serialization import deserialize_message, serialize_message
    n = len(serialize_message(deserialize_message(data, cls) if msg is None else msg))
    if n > len(data):
        raise McapIOError(f"{cls.__name__}: {len(data)} B received, but the message serialises to {n} B")
    return data[:n]


class McapWriter:
    """Atomic ros2-profile MCAP writer for already-serialised CDR messages.

    with McapWriter(out) as w:
        w.write("/vehicle/pose", "geometry_msgs/msg/PoseStamped", cdr_bytes, log_time_ns)
    """

    def __init__(self, path: str | os.PathLike, chunk_size: int = 4 * 1024 * 1024, library: str = "emiff",
                 flush_s: float | None = None):
        """flush_s: close the open chunk and fsync when the oldest unflushed message is that old (at the next
        write or `maybe_flush` call): a recorder killed with kill -9 loses at most that much (replay/record.py)."""
        from msg_codec.schema import schema_text  # codec helper: ros2msg text with its dependencies
        self._schema_text = schema_text
        self.path = Path(path)
        self.partial = self.path.with_name(self.path.name + ".partial")
        try:
            self._file = open(self.partial, "wb")
        except OSError as e:
            raise McapIOError(f"{self.path}: cannot write {self.partial.name} ({e.strerror or e}); "
                              f"does the folder {self.path.parent} exist?") from None
        self._writer = Writer(self._file, chunk_size=chunk_size, compression=CompressionType.ZSTD)
        self._writer.start(profile="ros2", library=library)
        self._schemas: dict[str, int] = {}
        self._channels: dict[str, tuple[int, str]] = {}
        self.counts: Counter[str] = Counter()       # messages per topic
        self.data_bytes: Counter[str] = Counter()   # CDR bytes per topic (before compression)
        self._closed = False
        self.flush_s = flush_s
        self._unflushed_since: float | None = None  # monotonic time of the oldest message not yet on disk

    def channel(self, topic: str, type_name: str, offered_qos: str | None = None) -> int:
        """Channel id of `topic`, registering its schema (once per type) and the channel on first use, with
        the publishers' QoS as rosbag2 stores it (channel metadata `offered_qos_profiles`, ros_runtime/qos.py
        text; default: what `emiff replay` offers)."""
        known = self._channels.get(topic)
        if known is not None:
            if known[1] != type_name:
                raise McapIOError(f"{self.path}: topic {topic} was registered as {known[1]}, now written as {type_name}")
            return known[0]
        if type_name not in self._schemas:
            text = self._schema_text(type_name)
            self._schemas[type_name] = self._writer.register_schema(
                name=type_name, encoding="ros2msg", data=text.encode("utf-8"))
        if offered_qos is None:
            from ros_runtime.qos import REPLAY_PUB, offered_qos_text
            offered_qos = offered_qos_text([REPLAY_PUB])
        cid = self._writer.register_channel(topic=topic, message_encoding="cdr", schema_id=self._schemas[type_name],
                                            metadata={"offered_qos_profiles": offered_qos})
        self._channels[topic] = (cid, type_name)
        return cid

    def write(self, topic: str, type_name: str, data: bytes, log_time_ns: int, publish_time_ns: int | None = None,
              sequence: int | None = None) -> None:
        """Add one CDR message; `sequence` defaults to the per-topic count (the converter passes the pair index)."""
        cid = self.channel(topic, type_name)
        self._writer.add_message(channel_id=cid, log_time=int(log_time_ns), data=bytes(data),
                                 publish_time=int(log_time_ns if publish_time_ns is None else publish_time_ns),
                                 sequence=self.counts[topic] if sequence is None else int(sequence))
        self.counts[topic] += 1
        self.data_bytes[topic] += len(data)
        if self._unflushed_since is None:
            self._unflushed_since = time.monotonic()
        self.maybe_flush()

    def maybe_flush(self) -> bool:
        """Flush (chunk, file, fsync) if flush_s is set and the oldest unflushed message is flush_s old."""
        if self.flush_s is None or self._unflushed_since is None or self._closed:
            return False
        if time.monotonic() - self._unflushed_since < self.flush_s:
            return False
        self._writer.flush()
        os.fsync(self._file.fileno())
        self._unflushed_since = None
        return True

    def add_metadata(self, name: str, data: dict[str, str]) -> None:
        bad = [k for k, v in data.items() if not isinstance(k, str) or not isinstance(v, str)]
        if bad:
            raise McapIOError(f"{self.path}: metadata {name!r} keys {bad} must map str -> str")
        self._writer.add_metadata(name, dict(data))

    def close(self) -> Path:
        """Write the summary and footer, then rename OUT.partial -> OUT."""
        if self._closed:
            return self.path
        self._closed = True
        try:
            self._writer.finish()
            self._file.flush()
            os.fsync(self._file.fileno())
        finally:
            self._file.close()
        try:
            os.replace(self.partial, self.path)
        except OSError as e:   # e.g. OUT is a folder: leave no .partial behind
            self.partial.unlink(missing_ok=True)
            raise McapIOError(f"{self.path}: cannot rename {self.partial.name} to it ({e.strerror or e})") from None
        return self.path

    def abort(self) -> None:
        """Drop everything written so far: no OUT, no OUT.partial."""
        if self._closed:
            return
        self._closed = True
        self._file.close()
        self.partial.unlink(missing_ok=True)

    def __enter__(self) -> "McapWriter":
        return self

    def __exit__(self, exc_type, exc, tb) -> None:
        if exc_type is None:
            self.close()
        else:
            self.abort()


@dataclass(frozen=True)
class RawMessage:
    topic: str
    type_name: str
    log_time_ns: int
    publish_time_ns: int
    sequence: int          # the converter's pair index; the per-topic count in recordings
    data: bytes


@dataclass(frozen=True)
class ChannelInfo:
    topic: str
    type_name: str
    count: int
    offered_qos: str | None = None     # channel metadata `offered_qos_profiles` (rosbag2's YAML), if any


@dataclass(frozen=True)
class McapSummary:
    channels: list[ChannelInfo]
    start_ns: int          # first and last log time of the file
    end_ns: int
    note: str | None = None   # an unfinished file: how many messages were recovered (replay/mcap_read.py)

    def topic_types(self) -> dict[str, str]:
        return {c.topic: c.type_name for c in self.channels}

    def offered_qos(self) -> dict[str, str | None]:
        return {c.topic: c.offered_qos for c in self.channels}


def _walk(path, w=None, chunks: bool = True):
    """replay.mcap_read.walk with its McapCorrupt as McapIOError (one line: file, record, offset, expected)."""
    from replay.mcap_read import McapCorrupt, walk
    try:
        yield from walk(path, w, chunks)
    except McapCorrupt as e:
        raise McapIOError(str(e)) from None
    except OSError as e:
        raise McapIOError(f"{path}: cannot read ({e.strerror or e})") from None


def read_summary(path: str | os.PathLike) -> McapSummary:
    """Topics of an MCAP with their schema name and message count, and the log-time range, from a full
    checked pass over the file (replay/mcap_read.py): a corrupt record raises McapIOError before anything is
    used; an unfinished file (no summary) gives what could be recovered, with `note` saying how much."""
    from replay.mcap_read import Walk
    w = Walk(Path(path))
    counts: Counter[int] = Counter()
    t0 = t1 = None
    for kind, *rest in _walk(path, w):
        if kind == "message":
            m = rest[2]
            counts[m.channel_id] += 1
            t0 = m.log_time if t0 is None else min(t0, m.log_time)
            t1 = m.log_time if t1 is None else max(t1, m.log_time)
    if w.note is not None and w.messages == 0:
        raise McapIOError(f"{path}: not a finalised MCAP and no complete message in its first "
                          f"{w.end_offset} B; nothing to recover")
    channels = []
    for cid, ch in sorted(w.channels.items()):
        schema = w.schemas.get(ch.schema_id)
        if ch.message_encoding != "cdr" or schema is None or schema.encoding != "ros2msg":
            raise McapIOError(f"{path}: channel {ch.topic} is {ch.message_encoding}/"
                              f"{schema.encoding if schema else 'no schema'}, expected cdr/ros2msg")
        channels.append(ChannelInfo(ch.topic, schema.name, int(counts.get(cid, 0)),
                                    (ch.metadata or {}).get("offered_qos_profiles")))
    return McapSummary(channels, int(t0 or 0), int(t1 or 0), w.note)


def iter_raw(path: str | os.PathLike, topics: Iterable[str] | None = None,
             notes: list[str] | None = None) -> Iterator[RawMessage]:
    """Messages in FILE order (the converter writes each pair's messages sorted by log time, pairs in
    data_info order, so file order is the intended replay order), each chunk checked before its messages
    come out. An unfinished file ends early; its recovery note is appended to `notes`."""
    from replay.mcap_read import Walk
    w = Walk(Path(path))
    topics = None if topics is None else set(topics)
    for kind, *rest in _walk(path, w):
        if kind != "message":
            continue
        schema, channel, message = rest
        if topics is None or channel.topic in topics:
            yield RawMessage(channel.topic, schema.name if schema else "", message.log_time,
                             message.publish_time, message.sequence, message.data)
    if w.note is not None and notes is not None:
        notes.append(w.note)


def read_metadata(path: str | os.PathLike) -> dict[str, dict[str, str]]:
    """All metadata records of an MCAP by name (a later record of the same name wins)."""
    return {rest[0].name: dict(rest[0].metadata) for kind, *rest in _walk(path, chunks=False) if kind == "metadata"}
