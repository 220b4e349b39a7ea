"""`emiff replay IN.mcap`: publish an MCAP's topics as live ROS 2 topics, with the recorded timing.

Messages go out as the raw CDR bytes of the file (publisher.publish(bytes), docs/architecture.md#mcap),
in file order (the converter's order: pairs in data_info order, each pair sorted by log time), at
log-time spacing divided by --rate. Each topic is published with the QoS its recording says the original
publisher offered (channel metadata `offered_qos_profiles`, as rosbag2 stores it; RELIABLE when absent),
unless --qos overrides it; topics whose message package is not installed (tf2_msgs is not on PyPI) are
left out with one line. --namespace NS puts every topic under NS; --pose-rate/--pose-offset-ms replace the
vehicle pose by a resampled localization stream (replay/pose_resample.py). Before the first
message the player waits (up to --wait-subscribers) until every publisher has a matched reader (or as many
as --readers TOPIC=N asks, e.g. a node and a recorder on one topic), so no frame is lost to discovery.
--lock-step TOPIC waits after each vehicle image for the response with that image's stamp (the vehicle
node's detections), counting timeouts; the clock is paused while waiting. The wait starts once that vehicle
frame is out (the image's camera_info and poses too; the whole pair for converter files), since a responder
needs all of them.
--start-at WALL_NS sends the first message at that wall-clock time (time.time_ns()), so two replays on two
hosts (`emiff link`: one per side) play in step; with --shift-stamps every header.stamp moves by the same
amount (WALL_NS - the first log time), so stamps are wall-clock times on both sides and receivers on the
other host measure latency against them, while messages of one frame keep equal stamps.
"""
from __future__ import annotations

import sys
import threading
import time
from collections import Counter, deque
from dataclasses import dataclass, field

from rclpy.qos import ReliabilityPolicy

from msg_codec.topics import CLOCK as CLOCK_TOPIC, FEATURE as FEATURE_TOPIC, VEHICLE_IMAGE, VEHICLE_POSE, relative
from replay.mcap_io import McapIOError, RawMessage, iter_raw, message_stamp_ns, msg_class, read_summary

DEFAULT_LOCK_TYPE = "visualization_msgs/msg/MarkerArray"
QOS_CHOICES = ("recorded", "reliable", "best_effort", "transient_local")
BEST_EFFORT_SETTLE_S = 1.0
_LOOP_GAP_NS = 100_000_000  # gap between passes when the file has < 2 vehicle frames (DAIR-V2X: 10 Hz)


@dataclass
class PlayOptions:
    rate: float = 1.0
    loop: bool = False
    start_s: float = 0.0
    limit: int | None = None            # vehicle frames (pairs) in total, over all passes
    clock: bool = False
    lock_step: str | None = None
    lock_type: str = DEFAULT_LOCK_TYPE
    lock_timeout_s: float = 5.0
    wait_subscribers_s: float = 5.0
    topics: list[str] | None = None
    restamp: bool = False
    min_readers: dict[str, int] = field(default_factory=dict)   # topic -> readers to wait for (else 1)
    start_at_ns: int | None = None      # wall clock (time.time_ns) of the first message
    shift_stamps: bool = False          # header.stamp += start_at_ns - first log time (needs start_at_ns)
    qos: dict[str, str] = field(default_factory=dict)   # topic ('' = every topic) -> profile name (QOS_CHOICES)
    namespace: str = ""
    pose_rate_hz: float | None = None
    pose_offset_ms: float = 0.0


@dataclass
class PlayStats:
    published: Counter = field(default_factory=Counter)
    vehicle_frames: int = 0
    passes: int = 0
    lock_waits: int = 0
    lock_timeouts: int = 0
    lock_stale: int = 0                 # responses whose stamp was not the awaited one (late answers)
    elapsed_s: float = 0.0

    def line(self) -> str:
        return (f"replay summary: messages={sum(self.published.values())} vehicle_frames={self.vehicle_frames} "
                f"passes={self.passes} lock_waits={self.lock_waits} lock_timeouts={self.lock_timeouts} "
                f"lock_stale={self.lock_stale} elapsed_s={self.elapsed_s:.2f}")


def cdr_stamp_ns(data: bytes) -> int:
    """header.stamp of a CDR message whose first field is a std_msgs/Header (layout as in restamp_cdr)."""
    order = "little" if data[1] & 1 else "big"
    return int.from_bytes(data[4:8], order, signed=True) * 1_000_000_000 + int.from_bytes(data[8:12], order)


def restamp_cdr(data: bytes, stamp_ns: int) -> bytes:
    """Overwrite header.stamp of a CDR message whose FIRST field is a std_msgs/Header.

    The 4-byte encapsulation header comes first (byte 1: 0x01 little endian, 0x00 big endian), then
    int32 sec and uint32 nanosec at payload offsets 0 and 4, already aligned (docs/architecture.md#cdr-serialisation).
    Patching 8 bytes avoids a deserialise/serialise round trip of a 6 MB image.
    """
    order = "little" if data[1] & 1 else "big"
    sec, nsec = divmod(int(stamp_ns), 1_000_000_000)
    return data[:4] + sec.to_bytes(4, order, signed=True) + nsec.to_bytes(4, order) + data[12:]


class _Restamper:
    """Per-type restamping: byte patch for header-first types, a round trip for MarkerArray's markers."""

    def __init__(self, type_name: str):
        self.cls = msg_class(type_name)
        fields = list(self.cls.get_fields_and_field_types().items())
        self.header_first = bool(fields) and fields[0] == ("header", "std_msgs/Header")
        self.markers = type_name == "visualization_msgs/msg/MarkerArray"

    def __call__(self, data: bytes, stamp: int) -> tuple[bytes, int]:
        """(bytes with header stamp(s) := stamp, stamp)."""
        if self.header_first:
            return restamp_cdr(data, stamp), stamp
        if self.markers:
            from rclpy.serialization import deserialize_message, serialize_message
            from msg_codec.camera import ns_to_stamp
            msg = deserialize_message(data, self.cls)
            for m in msg.markers:
                m.header.stamp = ns_to_stamp(stamp)
            return serialize_message(msg), stamp
        return data, stamp  # no stamp to rewrite


class _FrameClock:
    """--restamp: one wall-time stamp per recorded stamp, so that the messages of one frame (image, camera_info,
    poses: equal stamps in the file) keep equal stamps and still pair exactly; read when the first of them goes
    out. Remembers the last 256 recorded stamps."""

    def __init__(self, keep: int = 256):
        self._map: dict[tuple[int, int], int] = {}
        self._keep = keep

    def __call__(self, recorded_ns: tuple[int, int]) -> int:
        """(pass, recorded stamp) -> the wall-time stamp of that frame in that pass."""
        stamp = self._map.get(recorded_ns)
        if stamp is None:
            stamp = self._map[recorded_ns] = time.time_ns()
            if len(self._map) > self._keep:
                self._map.pop(next(iter(self._map)))
        return stamp


class _LockStep:
    """Waits for the response (on `topic`) that carries a given stamp."""

    def __init__(self, node, topic: str, type_name: str):
        from ros_runtime.qos import DETECTIONS
        self._cond = threading.Condition()
        self._stamps: deque[int | None] = deque()
        self.sub = node.create_subscription(msg_class(type_name), topic, self._on_msg, DETECTIONS)

    def _on_msg(self, msg) -> None:
        with self._cond:
            self._stamps.append(message_stamp_ns(msg))
            self._cond.notify_all()

    def wait(self, stamp_ns: int, timeout_s: float, stop: threading.Event, stats: PlayStats) -> bool:
        """True when the response came; a response without a stamp counts as the awaited one."""
        deadline = time.monotonic() + timeout_s
        with self._cond:
            while not stop.is_set():
                while self._stamps:
                    got = self._stamps.popleft()
                    if got is None or got == stamp_ns:
                        return True
                    stats.lock_stale += 1
                left = deadline - time.monotonic()
                if left <= 0:
                    return False
                self._cond.wait(min(left, 0.05))
        return False


def _vehicle_stamps(pairs_meta: dict[str, str] | None, path: str) -> list[int]:
    """Vehicle stamps from the converter's `emiff.pairs` metadata (replay/convert.py), [] without it."""
    if pairs_meta is None:
        return []
    from replay.pairs_meta import decode_pairs
    return [row.vehicle_stamp_ns for row in decode_pairs(pairs_meta, path)]


class Player:
    def __init__(self, node, path: str, opts: PlayOptions, stop: threading.Event):
        from replay.convert import METADATA_PAIRS
        from replay.mcap_io import read_metadata
        from ros_runtime.qos import CLOCK
        self.node, self.path, self.opts, self.stop = node, path, opts, stop
        self.summary = read_summary(path)   # a full checked pass: a corrupt file fails before anything is published
        if self.summary.note:
            print(f"emiff replay: {self.summary.note}", file=sys.stderr, flush=True)
        types = self.summary.topic_types()
        missing = [t for t in (opts.topics or []) if t not in types]
        if missing:
            raise McapIOError(f"{path}: no topic {', '.join(missing)}; it has {', '.join(sorted(types))}")
        extra = [f"{t}={n}" for t, n in opts.min_readers.items()
                 if t not in types or (opts.topics is not None and t not in opts.topics)]
        if extra:
            raise McapIOError(f"--readers {', '.join(extra)}: not a topic this replay publishes from {path}")
        self.topics = self._playable(types, opts.topics)
        pairs_meta = read_metadata(path).get(METADATA_PAIRS)
        self.grouped = pairs_meta is not None  # converter file: sequence = pair index
        self.vehicle_stamps = _vehicle_stamps(pairs_meta, path)
        self.qos = {t: self._qos_of(t, self.summary.offered_qos().get(t)) for t in self.topics}
        self.pubs = {t: node.create_publisher(msg_class(types[t]), opts.namespace + t, self.qos[t]) for t in self.topics}
        self.poses = self._resampled_poses()
        self.restampers = {t: _Restamper(types[t]) for t in self.topics} if opts.restamp else {}
        self.frame_clock = _FrameClock()
        span_s = (self.summary.end_ns - self.summary.start_ns) / 1e9
        if opts.start_s > span_s:
            raise McapIOError(f"--start {opts.start_s:g} s: past the end of {path} (it spans {span_s:.3f} s)")
        self.header_first = {t: _Restamper(types[t]).header_first for t in self.topics} if opts.shift_stamps else {}
        self.shift_ns = 0   # set in run(): start_at_ns - first log time, with --shift-stamps
        self.clock_pub = None
        if opts.clock:
            from rosgraph_msgs.msg import Clock
            self.clock_pub = node.create_publisher(Clock, CLOCK_TOPIC, CLOCK)
        self.lock = _LockStep(node, opts.lock_step, opts.lock_type) if opts.lock_step else None
        self.stats = PlayStats()

    def _playable(self, types: dict[str, str], wanted: list[str] | None) -> list[str]:
        """The file's topics (or those asked for) whose message class imports; the others named once."""
        out, left_out = [], []
        for t in types:
            if wanted is not None and t not in wanted:
                continue
            try:
                msg_class(types[t])
                out.append(t)
            except McapIOError:
                if wanted is not None:
                    raise
                left_out.append(f"{t} [{types[t]}]")
        if left_out:
            self.node.get_logger().info(f"not published (message package not installed): {', '.join(left_out)}")
        return out

    def _qos_of(self, topic: str, offered_text: str | None):
        """--qos for this topic (or for all), else the recorded offered QoS, else RELIABLE."""
        from ros_runtime.qos import (FEATURE, REPLAY_PUB, QosTextError, best_effort, parse_offered_qos, reliable,
                                   replay_qos)
        choice = self.opts.qos.get(topic, self.opts.qos.get("", "recorded"))
        if choice == "reliable":
            return reliable()
        if choice == "best_effort":
            return best_effort()
        if choice == "transient_local":
            return reliable(latched=True)
        # without a recorded QoS, the feature topic is offered as the infrastructure node offers it
        fallback = FEATURE if topic.endswith(relative(FEATURE_TOPIC)) else REPLAY_PUB
        try:
            return replay_qos(parse_offered_qos(offered_text or "", f"{self.path}: {topic} offered_qos_profiles"), fallback)
        except QosTextError as e:
            raise McapIOError(f"{e}; pass --qos {topic}=reliable to replay it anyway") from None

    def _resampled_poses(self) -> list:
        """--pose-rate: the vehicle pose stream rebuilt at that rate and offset (stamp order), else []."""
        from replay.convert import VEHICLE_POSE
        if self.opts.pose_rate_hz is None:
            return []
        if VEHICLE_POSE not in self.topics:
            raise McapIOError(f"--pose-rate: {self.path} has no {VEHICLE_POSE} to resample (or it is not replayed)")
        from replay.pose_resample import resample
        return resample([(m.log_time_ns, m.data) for m in iter_raw(self.path, [VEHICLE_POSE])],
                        self.opts.pose_rate_hz, self.opts.pose_offset_ms)

    def wait_for_subscribers(self) -> None:
        """Until every publisher has a matched reader, and the lock-step reader a matched writer (or the
        timeout): nothing lost to discovery."""
        deadline = time.monotonic() + self.opts.wait_subscribers_s
        pubs = list(self.pubs.items()) + ([(CLOCK_TOPIC, self.clock_pub)] if self.clock_pub else [])

        def lonely() -> list[str]:
            out = [f"{p.topic_name} ({p.get_subscription_count()}/{self.opts.min_readers.get(t, 1)} readers)"
                   for t, p in pubs if p.get_subscription_count() < self.opts.min_readers.get(t, 1)]
            if self.lock is not None and self.lock.sub.get_publisher_count() == 0:
                out.append(f"{self.opts.lock_step} (lock-step, no publisher)")
            return out
        said: list[str] = []
        while not self.stop.is_set() and time.monotonic() < deadline and lonely():
            if lonely() != said:   # say so whenever the matched readers change: a user sees what is missing
                said = lonely()
                self.node.get_logger().info(f"waiting for readers on {', '.join(said)}")
            self.stop.wait(0.05)
        if any(q.reliability == ReliabilityPolicy.BEST_EFFORT for q in self.qos.values()) and not lonely():
            # a BEST_EFFORT sample sent before the reader has matched this writer in turn is lost (nothing is
            # resent): give discovery a moment to finish on the readers' side too
            self.stop.wait(BEST_EFFORT_SETTLE_S)
        if lonely() and self.opts.wait_subscribers_s > 0:
            self.node.get_logger().info(f"no subscriber after {self.opts.wait_subscribers_s:.1f} s on {', '.join(lonely())}")

    def _pass_span_ns(self, first_ns: int) -> int:
        """Log-time offset between looped passes, so that vehicle frames keep their period across the seam:
        (last - first vehicle stamp) + the median vehicle frame period, from the converter's pair list;
        for other files the file's span plus its mean vehicle frame gap."""
        v = sorted(s for s in self.vehicle_stamps if s >= first_ns)
        if len(v) > 1:
            gaps = sorted(b - a for a, b in zip(v, v[1:]))
            return v[-1] - v[0] + max(gaps[len(gaps) // 2], 1)
        n_vehicle = next((c.count for c in self.summary.channels if c.topic == VEHICLE_IMAGE), 0)
        span = max(self.summary.end_ns - first_ns, 0)
        gap = span // (n_vehicle - 1) if n_vehicle > 1 else _LOOP_GAP_NS
        return span + max(gap, 1)

    def run(self) -> PlayStats:
        self.wait_for_subscribers()
        t0 = time.monotonic()
        start_ns = self.summary.start_ns + int(self.opts.start_s * 1e9)
        pass_span = self._pass_span_ns(start_ns)
        t0_wall = time.monotonic_ns()
        if self.opts.start_at_ns is not None:   # the same instant for every replay given this WALL_NS
            t0_wall += self.opts.start_at_ns - time.time_ns()
            self.shift_ns = self.opts.start_at_ns - start_ns if self.opts.shift_stamps else 0
        while not self.stop.is_set() and not self._limit_reached():
            offset = self.stats.passes * pass_span  # log-time offset of this pass
            t0_wall = self._play_pass(start_ns, offset, t0_wall)
            self.stats.passes += 1
            if not self.opts.loop or self.stats.vehicle_frames == 0:
                break
        self.stats.elapsed_s = time.monotonic() - t0  # from the first message, discovery wait excluded
        return self.stats

    def _limit_reached(self) -> bool:
        return self.opts.limit is not None and self.stats.vehicle_frames >= self.opts.limit

    def _play_pass(self, start_ns: int, offset_ns: int, t0_wall: int) -> int:
        """One pass over the file; returns the (possibly shifted by lock-step pauses) wall anchor."""
        first_seq = None
        remaining = None if self.opts.limit is None else self.opts.limit - self.stats.vehicle_frames
        last_clock = None
        awaited = None  # (stamp sent, RawMessage) of the vehicle image whose response is due once its frame is out
        pose_i = 0      # next resampled pose (--pose-rate)
        for msg in iter_raw(self.path, self.topics):
            if self.stop.is_set():
                break
            if msg.log_time_ns < start_ns:
                continue
            if awaited is not None and self._frame_done(awaited[1], msg):
                t0_wall += self._lock_wait(awaited[0])
                awaited = None
            first_seq = msg.sequence if first_seq is None else first_seq
            if remaining is not None and not self._within_limit(msg, first_seq, remaining):
                if self.grouped:
                    break  # converter files keep a pair's messages together: nothing more to play
                continue
            t_log = msg.log_time_ns + offset_ns
            target = t0_wall + int((t_log - start_ns) / self.opts.rate)
            self._sleep_until(target)
            if self.stop.is_set():
                break
            if self.clock_pub is not None and t_log != last_clock:
                self._publish_clock(t_log)
                last_clock = t_log
            if self.poses:
                pose_i = self._publish_poses(pose_i, msg.log_time_ns, offset_ns)
                if msg.topic == VEHICLE_POSE:
                    continue
            sent_stamp = self._publish(msg)
            if msg.topic == VEHICLE_IMAGE:
                self.stats.vehicle_frames += 1
                if self.lock is not None:
                    awaited = (sent_stamp, msg)
        if awaited is not None and not self.stop.is_set():
            t0_wall += self._lock_wait(awaited[0])
        return t0_wall

    def _publish_poses(self, i: int, log_time_ns: int, offset_ns: int) -> int:
        """Resampled poses up to one period past this message's log time (so an image always has a pose on
        both sides when it goes out); returns the index of the next one."""
        lead = int(1e9 / self.opts.pose_rate_hz)
        pub = self.pubs[VEHICLE_POSE]
        while i < len(self.poses) and self.poses[i].stamp_ns <= log_time_ns + lead:
            data = self.poses[i].data if not offset_ns else restamp_cdr(self.poses[i].data, self.poses[i].stamp_ns + offset_ns)
            pub.publish(data)
            self.stats.published[VEHICLE_POSE] += 1
            i += 1
        return i

    def _frame_done(self, image: RawMessage, msg: RawMessage) -> bool:
        """Lock-step waits once the vehicle frame is out: its camera_info and poses follow the image at the
        same stamp, and a responder needs them all (converter files: the whole pair, i.e. the same sequence)."""
        if self.grouped:
            return msg.sequence != image.sequence
        return msg.log_time_ns != image.log_time_ns

    def _within_limit(self, msg: RawMessage, first_seq: int, remaining: int) -> bool:
        """Converter files: the pair index (sequence) decides. Others: stop at the vehicle frame after the last."""
        if self.grouped:
            return msg.sequence - first_seq < remaining
        if msg.topic == VEHICLE_IMAGE:
            return self.stats.vehicle_frames < self.opts.limit
        return not self._limit_reached()

    def _sleep_until(self, target_ns: int) -> None:
        while not self.stop.is_set():
            left = (target_ns - time.monotonic_ns()) / 1e9
            if left <= 0:
                return
            self.stop.wait(min(left, 0.05))

    def _publish(self, msg: RawMessage) -> int:
        """Publish the raw bytes (restamped when asked); returns the stamp that went out."""
        data, stamp = msg.data, msg.log_time_ns
        if self.opts.restamp:  # publish wall time: receivers measure latency against it
            data, stamp = self.restampers[msg.topic](data, self.frame_clock((self.stats.passes, msg.log_time_ns)))
        elif self.shift_ns and self.header_first[msg.topic]:
            stamp = cdr_stamp_ns(data) + self.shift_ns
            data = restamp_cdr(data, stamp)
        self.pubs[msg.topic].publish(data)
        self.stats.published[msg.topic] += 1
        return stamp

    def _publish_clock(self, t_ns: int) -> None:
        from rosgraph_msgs.msg import Clock
        from msg_codec.camera import ns_to_stamp
        self.clock_pub.publish(Clock(clock=ns_to_stamp(t_ns)))

    def _lock_wait(self, stamp_ns: int) -> int:
        """Wait for the response to the vehicle frame just sent; returns the nanoseconds spent waiting."""
        t = time.monotonic_ns()
        self.stats.lock_waits += 1
        if not self.lock.wait(stamp_ns, self.opts.lock_timeout_s, self.stop, self.stats) and not self.stop.is_set():
            self.stats.lock_timeouts += 1
            self.node.get_logger().warning(
                f"lock-step: no {self.opts.lock_step} for stamp {stamp_ns} within {self.opts.lock_timeout_s:.2f} s "
                f"({self.stats.lock_timeouts} timeouts so far)")
        return time.monotonic_ns() - t

    def flush(self, timeout_s: float = 2.0) -> None:
        """Let RELIABLE readers acknowledge the last samples before the publishers go away."""
        from rclpy.duration import Duration
        for p in self.pubs.values():
            p.wait_for_all_acked(Duration(nanoseconds=int(timeout_s * 1e9)))
