"""`emiff record TOPIC... -o OUT.mcap`: raw subscriptions written to an MCAP (docs/architecture.md#files profile).

Types come from the ROS graph (the recorder waits until each topic has a publisher), schema text from
msg_codec.schema. Subscriptions are raw (exact wire bytes), with the publishers' reliability and
durability (ros_runtime/qos.py), and each channel stores the publishers' offered QoS as rosbag2 does
(channel metadata `offered_qos_profiles`), so `emiff replay` (and `ros2 bag play`) offer it again.
log_time = the message's stamp (header.stamp, or the first marker's for a MarkerArray, read from a
deserialised copy) else the receive time; publish_time = receive time.
TF: tf2_msgs is not on PyPI, so /tf cannot be subscribed here; when pose topics of the replay are recorded
(and /tf is not), /tf and /tf_static are derived from them as `emiff convert` writes them (msg_codec/tf.py).
The file is finalised on Ctrl-C/SIGTERM too: a recorder keeps what it got (OUT.partial, then rename).
Killed without a chance to finalise (kill -9, power loss), OUT.partial holds every message older than
FLUSH_S (the open chunk is closed and fsynced every FLUSH_S, checked at each message and every 50 ms):
at most FLUSH_S + 50 ms of data (< 1 s) is lost. `emiff replay` / `emiff eval --mcap` read such a file and
say how many messages they recovered; `emiff recover OUT.partial OUT.mcap` makes a finalised copy.

Library use (the demo records inputs, features, detections and GT into one MCAP):
    writer = McapWriter(out); rec = Recorder(node, writer, topics)   # then spin node; writer.close()
"""
from __future__ import annotations

import threading
import time
from collections import Counter

from replay.convert import TF_TYPE
from replay.errors import ReplayError
from replay.mcap_io import McapWriter, exact_cdr, message_stamp_ns, msg_class

# Nodes that are always present and never recorded unless named: discovery noise.
_GRAPH_NOISE = ("/rosout", "/parameter_events")
FLUSH_S = 0.5   # seconds of messages a recorder holds in memory at most (see the module docstring)


class RecordError(ReplayError):
    """Recording could not start (topic never seen, ambiguous type); the message says which topic."""


def discover_types(node, topics: list[str], timeout_s: float, stop: threading.Event | None = None) -> dict[str, str]:
    """Wait until every topic has a publisher in the graph; returns topic -> 'pkg/msg/Type'."""
    deadline = time.monotonic() + timeout_s
    while True:
        graph = {name: types for name, types in node.get_topic_names_and_types()}
        if all(t in graph and node.count_publishers(t) > 0 for t in topics):
            break
        if time.monotonic() >= deadline or (stop is not None and stop.is_set()):
            missing = [t for t in topics if t not in graph or node.count_publishers(t) == 0]
            seen = sorted(n for n in graph if n not in _GRAPH_NOISE)
            raise RecordError(f"topic(s) {', '.join(missing)} have no publisher after {timeout_s:.1f} s; "
                              f"topics seen: {', '.join(seen) or 'none'}")
        time.sleep(0.05)
    out = {}
    for t in topics:
        if len(graph[t]) != 1:
            raise RecordError(f"topic {t} is published with several types {graph[t]}; expected one")
        out[t] = graph[t][0]
        msg_class(out[t])  # importable and well-formed, or a clear error now
    return out


class Recorder:
    """Raw subscriptions on `node` for `topics`, each message written to `writer` as it arrives."""

    def __init__(self, node, writer: McapWriter, topics: list[str], discover_timeout_s: float = 10.0,
                 depth: int = 100, stop: threading.Event | None = None):
        from ros_runtime.qos import matching_subscription_qos, offered_qos_text
        from msg_codec.tf import TF_TOPIC, TfFromPoses
        self.writer = writer
        self.counts: Counter[str] = Counter()
        self._lock = threading.Lock()  # a multi-threaded executor may run two callbacks at once
        self.types = discover_types(node, list(topics), discover_timeout_s, stop)
        self._subs = []
        derive_tf = TF_TOPIC not in self.types and any(TfFromPoses.kind(t) for t in self.types)
        self.tf = TfFromPoses() if derive_tf else None
        if derive_tf:
            from replay.convert import register_tf
            register_tf(writer)
        for topic, type_name in self.types.items():
            offered = [i.qos_profile for i in node.get_publishers_info_by_topic(topic)]
            qos = matching_subscription_qos(offered, depth)
            cls = msg_class(type_name)
            self._subs.append(node.create_subscription(
                cls, topic, self._callback(topic, type_name, cls), qos, raw=True))
            writer.channel(topic, type_name, offered_qos_text(offered))  # registered even if nothing arrives

    def _callback(self, topic: str, type_name: str, cls: type):
        from rclpy.serialization import deserialize_message

        def on_message(data: bytes) -> None:
            receive_ns = time.time_ns()
            msg = deserialize_message(data, cls)
            stamp = message_stamp_ns(msg)
            data = exact_cdr(data, cls, msg)  # without the RTPS alignment padding of small samples
            with self._lock:
                self.writer.write(topic, type_name, data, receive_ns if stamp is None else stamp, receive_ns)
                self.counts[topic] += 1
                for tf_topic, tf_stamp, tf_data in (self.tf.add(topic, msg) if self.tf is not None else ()):
                    self.writer.write(tf_topic, TF_TYPE, tf_data, tf_stamp, receive_ns)
        return on_message

    def tick(self) -> None:
        """Flush on the time bound while no message arrives (call it from the spin loop)."""
        with self._lock:
            self.writer.maybe_flush()


def _drain(node, rec: Recorder, limit_s: float = 1.0) -> None:
    """After Ctrl-C / SIGTERM: write the samples the readers already hold (delivered and acknowledged, not yet
    taken), so a recording keeps everything that reached it; bounded for topics that keep publishing."""
    import rclpy
    t_end = time.monotonic() + limit_s
    while time.monotonic() < t_end:
        before = sum(rec.counts.values())
        rclpy.spin_once(node, timeout_sec=0.0)
        if sum(rec.counts.values()) == before:
            return


def record(topics: list[str], out: str, duration_s: float | None = None, count: int | None = None,
           count_topic: str | None = None, discover_timeout_s: float = 10.0,
           stop: threading.Event | None = None, metadata: dict[str, dict[str, str]] | None = None) -> Counter:
    """Record in this process (rclpy must be initialised). Stops on `stop`, after `duration_s`, or when
    `count` messages arrived on `count_topic` (on every topic when count_topic is None)."""
    import rclpy
    stop = stop or threading.Event()
    node = rclpy.create_node("emiff_record")
    writer = McapWriter(out, library="emiff record", flush_s=FLUSH_S)
    try:
        try:
            rec = Recorder(node, writer, topics, discover_timeout_s, stop=stop)
        except BaseException:
            writer.abort()  # nothing recorded yet: leave no file
            raise
        for name, data in (metadata or {}).items():
            writer.add_metadata(name, data)
        t_end = None if duration_s is None else time.monotonic() + duration_s
        watched = [count_topic] if count_topic else list(rec.types)
        while not stop.is_set():
            rclpy.spin_once(node, timeout_sec=0.05)
            rec.tick()
            if t_end is not None and time.monotonic() >= t_end:
                break
            if count is not None and all(rec.counts[t] >= count for t in watched):
                break
        if stop.is_set():
            _drain(node, rec)
        writer.close()
        return rec.counts
    finally:
        writer.abort()  # no-op after close(); drops the partial only when close() was never reached
        node.destroy_node()
