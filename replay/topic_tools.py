"""`emiff topic list|hz|bw|echo`: small equivalents of `ros2 topic` (ros2cli is not on PyPI,
docs/architecture.md#what-pypi-lacks).

  list              topic names and types
  hz TOPIC          receive rate; min/max/std of the inter-arrival times over a window
  bw TOPIC          EXACT serialised bytes per message (raw subscription: the CDR as on the wire,
                    less RTPS alignment padding, = len(serialize_message(msg))), mean/min/max and bytes/s
  echo TOPIC        MarkerArray as a table of boxes; DiagnosticArray as every status with every key: value;
                    other types as a short field summary

hz/bw/echo end by themselves with --count N or --duration S and then print one `... summary:` line.
"""
from __future__ import annotations

import math
import threading
import time

from replay.mcap_io import exact_cdr, msg_class


def _stats(values: list[float]) -> tuple[float, float, float, float]:
    """mean, min, max, population std of a non-empty list."""
    n = len(values)
    mean = sum(values) / n
    return mean, min(values), max(values), math.sqrt(sum((v - mean) ** 2 for v in values) / n)


class TopicTool:
    """Subscribe to one topic (type from the graph, publishers' QoS) and count/stop as asked.
    LIVE_ONLY: a VOLATILE reader even for TRANSIENT_LOCAL writers (the feature topic), so a rate or bandwidth
    is not inflated by the writers' history arriving at once on match."""
    LIVE_ONLY = False

    def __init__(self, node, topic: str, count: int | None, duration_s: float | None, discover_s: float, raw: bool):
        from ros_runtime.qos import matching_subscription_qos
        from replay.record import discover_types
        self.node, self.topic, self.count, self.duration_s = node, topic, count, duration_s
        self.type_name = discover_types(node, [topic], discover_s)[topic]
        self.cls = msg_class(self.type_name)
        qos = matching_subscription_qos([i.qos_profile for i in node.get_publishers_info_by_topic(topic)])
        if self.LIVE_ONLY:
            from rclpy.qos import DurabilityPolicy
            qos.durability = DurabilityPolicy.VOLATILE
        self.received = 0
        node.create_subscription(self.cls, topic, self._on_message, qos, raw=raw)

    def _on_message(self, msg) -> None:
        self.received += 1
        self.handle(msg, time.monotonic())

    def handle(self, msg, t: float) -> None:
        raise NotImplementedError

    def report(self) -> None:
        """Periodic line while running (once a second)."""

    def spin(self, stop: threading.Event) -> None:
        import rclpy
        t_end = None if self.duration_s is None else time.monotonic() + self.duration_s
        next_report = time.monotonic() + 1.0
        while not stop.is_set():
            rclpy.spin_once(self.node, timeout_sec=0.05)
            now = time.monotonic()
            if (self.count is not None and self.received >= self.count) or (t_end is not None and now >= t_end):
                return
            if now >= next_report:
                self.report()
                next_report = now + 1.0


class Hz(TopicTool):
    LIVE_ONLY = True

    def __init__(self, *args, window: int = 100, **kw):
        super().__init__(*args, **kw)
        self.window = window
        self.times: list[float] = []

    def handle(self, _data: bytes, t: float) -> None:
        self.times = (self.times + [t])[-(self.window + 1):]  # window deltas need window + 1 times

    def _line(self) -> str | None:
        if len(self.times) < 2:
            return None
        deltas = [b - a for a, b in zip(self.times, self.times[1:])]
        mean, lo, hi, std = _stats(deltas)
        return (f"rate_hz={1.0 / mean:.3f} min_s={lo:.4f} max_s={hi:.4f} std_s={std:.4f} "
                f"window={len(deltas)}")

    def report(self) -> None:
        line = self._line()
        print(line if line else f"{self.topic}: waiting for 2 messages", flush=True)

    def summary(self) -> str:
        return f"hz summary: topic={self.topic} messages={self.received} {self._line() or 'rate_hz=nan'}"


class Bw(TopicTool):
    LIVE_ONLY = True

    def __init__(self, *args, each: bool = False, **kw):
        super().__init__(*args, **kw)
        self.each = each
        self.sizes: list[int] = []
        self.times: list[float] = []
        self.wire_bytes = 0  # as delivered, with the RTPS alignment padding of small samples

    def handle(self, data: bytes, t: float) -> None:
        self.wire_bytes += len(data)
        n = len(exact_cdr(data, self.cls))  # = len(serialize_message(msg)): RTPS padding removed
        self.sizes.append(n)
        self.times.append(t)
        if self.each:
            print(f"msg {len(self.sizes)}: {n} B", flush=True)

    def _line(self) -> str:
        if not self.sizes:
            return "mean_B=nan min_B=0 max_B=0 bytes_per_s=nan"
        mean, lo, hi, _ = _stats([float(s) for s in self.sizes])
        span = self.times[-1] - self.times[0]
        # bytes/s over the inter-arrival span: every message but the first arrived within it
        rate = sum(self.sizes[1:]) / span if span > 0 else float("nan")
        return f"mean_B={mean:.1f} min_B={int(lo)} max_B={int(hi)} bytes_per_s={rate:.1f}"

    def report(self) -> None:
        print(f"{self.topic}: {self._line()}", flush=True)

    def summary(self) -> str:
        return (f"bw summary: topic={self.topic} messages={len(self.sizes)} total_B={sum(self.sizes)} "
                f"wire_B={self.wire_bytes} {self._line()}")


def _field_summary(msg, depth: int = 0, max_depth: int = 2) -> list[str]:
    """One line per field; sequences as their length (and values when short), nested messages indented."""
    lines = []
    from msg_codec.camera import stamp_to_ns
    pad = "  " * depth
    for name in msg.get_fields_and_field_types():
        v = getattr(msg, name)
        if hasattr(v, "get_fields_and_field_types"):
            if name == "stamp" or (hasattr(v, "sec") and hasattr(v, "nanosec")):
                lines.append(f"{pad}{name}: {stamp_to_ns(v)} ns")
            elif depth < max_depth:
                lines.append(f"{pad}{name}:")
                lines.extend(_field_summary(v, depth + 1, max_depth))
            else:
                lines.append(f"{pad}{name}: <{type(v).__name__}>")
        elif isinstance(v, (bytes, str)):
            lines.append(f"{pad}{name}: {v[:60]!r}{'...' if len(v) > 60 else ''} ({len(v)} {'B' if isinstance(v, bytes) else 'chars'})")
        elif hasattr(v, "__len__"):
            items = list(v[:12]) if len(v) <= 12 else None
            shown = "[" + ", ".join(f"{float(x):.6g}" if isinstance(x, (int, float)) else type(x).__name__
                                    for x in items) + "]" if items is not None else ""
            lines.append(f"{pad}{name}: <{len(v)} items> {shown}".rstrip())
        else:
            lines.append(f"{pad}{name}: {v}")
    return lines


def _box_table(msg) -> list[str]:
    from msg_codec.markers import marker_array_to_boxes
    boxes, scores, stamp_ns = marker_array_to_boxes(msg)  # (N, 7), (N,)
    frame = msg.markers[0].header.frame_id
    lines = [f"stamp {stamp_ns} ns, frame {frame}, {len(boxes)} boxes",
             f"{'rank':>4} {'x':>9} {'y':>9} {'z':>8} {'l':>7} {'w':>7} {'h':>7} {'yaw_deg':>8} {'score':>7}"]
    for rank, (b, s) in enumerate(zip(boxes, scores)):
        x, y, z, l, w, h, yaw = b
        lines.append(f"{rank:>4} {x:9.3f} {y:9.3f} {z:8.3f} {l:7.3f} {w:7.3f} {h:7.3f} "
                     f"{math.degrees(yaw):8.2f} {s:7.4f}")
    return lines


_LEVELS = {0: "OK", 1: "WARN", 2: "ERROR", 3: "STALE"}


def _diagnostics_lines(msg) -> list[str]:
    """A DiagnosticArray: its stamp, then per status its name, level, message, hardware id and every key: value."""
    lines = [f"stamp {int(msg.header.stamp.sec) * 1_000_000_000 + int(msg.header.stamp.nanosec)} ns, "
             f"{len(msg.status)} status"]
    for s in msg.status:
        level = s.level[0] if isinstance(s.level, (bytes, bytearray)) else int(s.level)
        lines.append(f"{s.name}: {_LEVELS.get(level, level)} {s.message!r} hardware_id {s.hardware_id!r}")
        lines += [f"  {kv.key}: {kv.value}" for kv in s.values]
    return lines


class Echo(TopicTool):
    def handle(self, msg, _t: float) -> None:
        from msg_codec.errors import CodecError
        lines = [f"--- {self.topic} [{self.type_name}] #{self.received}"]
        if self.type_name == "diagnostic_msgs/msg/DiagnosticArray":
            lines += _diagnostics_lines(msg)
        elif self.type_name == "visualization_msgs/msg/MarkerArray":
            try:
                lines += _box_table(msg)
            except CodecError as e:  # not our box encoding: show the fields instead
                lines += [f"(not a box array: {e})"] + _field_summary(msg, max_depth=1)
        else:
            lines += _field_summary(msg)
        print("\n".join(lines), flush=True)

    def summary(self) -> str:
        return f"echo summary: topic={self.topic} messages={self.received}"


def list_topics(node, wait_s: float) -> None:
    time.sleep(wait_s)  # discovery runs in Fast DDS threads; the graph fills while we wait
    for name, types in sorted(node.get_topic_names_and_types()):
        print(f"{name} [{', '.join(types)}]")
