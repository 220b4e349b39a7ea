"""/diagnostics for the nodes (docs/architecture.md#topics-frames-and-stamps: latency, bytes, infra feature age, fused or vehicle-only).

One DiagnosticArray with one DiagnosticStatus per call. Numbers become repr(float) / str(int) strings so a reader
gets them back exactly; `diagnostic_values` is the inverse. The per-frame records the two nodes publish are read
back typed with `read_frame_diagnostics` and written typed with `VehicleFrameStatus` / `InfraFrameStatus`
(`.to_msg`): the key/value strings stay the wire format of diagnostic_msgs (the keys: docs/nodes.md).
"""
from __future__ import annotations

from dataclasses import dataclass, field
from enum import IntEnum

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from msg_codec.camera import ns_to_stamp, stamp_to_ns
from msg_codec.errors import InvalidValue


class Level(IntEnum):
    """DiagnosticStatus levels (a `byte` field: rclpy wants a 1-byte bytes value)."""
    OK = 0
    WARN = 1
    ERROR = 2
    STALE = 3


def _text(key: str, v) -> str:
    if isinstance(v, bool) or not isinstance(v, (str, int, float)):
        raise InvalidValue(f"diagnostic value {key}={v!r}: expected str, int or float")
    return v if isinstance(v, str) else repr(float(v)) if isinstance(v, float) else str(v)


def diagnostic_array(stamp_ns: int, name: str, level: int, message: str,
                     values: dict[str, str | float], hardware_id: str = "") -> DiagnosticArray:
    """One status `name` at `level` (Level or 0..3) with key/values, stamped `stamp_ns`."""
    lvl = Level(int(level))
    status = DiagnosticStatus(level=bytes([lvl]), name=name, message=message, hardware_id=hardware_id,
                              values=[KeyValue(key=str(k), value=_text(str(k), v)) for k, v in values.items()])
    arr = DiagnosticArray(status=[status])
    arr.header.stamp = ns_to_stamp(stamp_ns)
    return arr


def diagnostic_values(msg: DiagnosticArray, name: str | None = None) -> dict[str, str]:
    """key -> value strings of the first status (or the first named `name`); {} if there is none."""
    for s in msg.status:
        if name is None or s.name == name:
            return {kv.key: kv.value for kv in s.values}
    return {}


VEHICLE_NODE, INFRA_NODE = "emiff_vehicle_node", "emiff_infra_node"


@dataclass(frozen=True)
class VehicleFrameStatus:
    """What the vehicle node publishes for one frame. `error` set: the frame failed (ERROR, no timings);
    `fused`: OK; otherwise WARN vehicle-only. Feature fields are -1 / 0 for a vehicle-only frame."""
    stamp_ns: int
    timings_ms: dict[str, float]     # decode_ms, prepare_ms, model_ms (empty when the frame failed)
    fused: bool
    reason: str
    waited_ms: float
    boxes: int
    pose: str                        # "exact" or "interpolated"
    pose_gap_ms: float
    feature_stamp_ns: int
    feature_age_ms: float
    feature_payload_bytes: int
    feature_frame_bytes: int
    frames_dropped: int              # skipped + dropped for overload + lost in DDS
    queue_jobs: int
    frame_ms: float
    io_s: float                      # cumulative, as are compute_s, model_s and the counters
    compute_s: float
    model_s: float
    counts: dict[str, int]           # frames_fused, frames_vehicle_only, frames_failed, bad_features, ...
    error: str = ""

    def to_msg(self, hardware_id: str) -> DiagnosticArray:
        level, text = ((Level.ERROR, "error") if self.error else (Level.OK, "fused") if self.fused
                       else (Level.WARN, "vehicle-only"))
        head = {"error": self.error} if self.error else dict(self.timings_ms)
        values = {**head, "fused": int(self.fused), "reason": self.reason, "waited_ms": self.waited_ms,
                  "boxes": self.boxes, "pose": self.pose, "pose_gap_ms": self.pose_gap_ms,
                  "feature_stamp_ns": self.feature_stamp_ns, "feature_age_ms": self.feature_age_ms,
                  "feature_payload_bytes": self.feature_payload_bytes, "feature_frame_bytes": self.feature_frame_bytes,
                  "frames_dropped": self.frames_dropped, "queue_jobs": self.queue_jobs, "frame_ms": self.frame_ms,
                  "io_s": self.io_s, "compute_s": self.compute_s, "model_s": self.model_s, **self.counts}
        return diagnostic_array(self.stamp_ns, VEHICLE_NODE, level, text, values, hardware_id)


@dataclass(frozen=True)
class InfraFrameStatus:
    """What the infrastructure node publishes for one feature it sent (always OK: a failed frame sends none)."""
    stamp_ns: int
    timings_ms: dict[str, float]     # decode_ms, prepare_ms, model_ms, encode_ms
    payload_bytes: int
    frame_bytes: int                 # the message's data, signature included
    signature_bytes: int
    frames_failed: int               # cumulative, as are skipped, busy_s, model_s, io_s
    seq: int
    skipped: int
    frame_ms: float
    busy_s: float
    model_s: float
    io_s: float

    def to_msg(self, hardware_id: str) -> DiagnosticArray:
        values = {**self.timings_ms, "payload_bytes": self.payload_bytes, "frame_bytes": self.frame_bytes,
                  "signature_bytes": self.signature_bytes, "frames_failed": self.frames_failed, "seq": self.seq,
                  "skipped": self.skipped, "frame_ms": self.frame_ms, "busy_s": self.busy_s,
                  "model_s": self.model_s, "io_s": self.io_s}
        return diagnostic_array(self.stamp_ns, INFRA_NODE, Level.OK, "feature sent", values, hardware_id)


@dataclass(frozen=True)
class FrameDiagnostics:
    """One node's /diagnostics status for one frame, typed. Vehicle node: `fused`, `reason`, the feature used
    (stamp, age, payload and frame bytes; -1 / 0 when vehicle-only), `boxes`. Infrastructure node: the feature
    sent (`payload_bytes`, `frame_bytes`, `seq`). Both: stage latencies in `timings_ms` (every `*_ms` key)
    and every value as published in `values` (counters: `count(key)`)."""
    node: str
    stamp_ns: int
    level: Level
    message: str
    values: dict[str, str] = field(repr=False)

    def _num(self, key: str, kind, default):
        v = self.values.get(key)
        if v is None:
            return default
        try:
            return kind(float(v)) if kind is int and "." in v else kind(v)
        except ValueError:
            raise InvalidValue(f"/diagnostics of {self.node} at stamp {self.stamp_ns}: {key}={v!r} is not "
                               f"{'an integer' if kind is int else 'a number'}") from None

    def number(self, key: str) -> float:
        """Any numeric value (a cumulative `*_s`, a `*_ms`); 0.0 if absent."""
        return self._num(key, float, 0.0)

    def count(self, key: str) -> int:
        return self._num(key, int, 0)

    @property
    def fused(self) -> bool:
        return self.values.get("fused") == "1"

    @property
    def reason(self) -> str:
        return self.values.get("reason", "")

    @property
    def error(self) -> str:
        return self.values.get("error", "")

    @property
    def pose(self) -> str:
        return self.values.get("pose", "")

    @property
    def waited_ms(self) -> float:
        return self._num("waited_ms", float, 0.0)

    @property
    def pose_gap_ms(self) -> float:
        return self._num("pose_gap_ms", float, 0.0)

    @property
    def boxes(self) -> int:
        return self._num("boxes", int, 0)

    @property
    def feature_stamp_ns(self) -> int:
        return self._num("feature_stamp_ns", int, -1)

    @property
    def feature_age_ms(self) -> float:
        return self._num("feature_age_ms", float, -1.0)

    @property
    def feature_payload_bytes(self) -> int:
        """Vehicle node: the payload of the feature this frame used (its AB cost); 0 when vehicle-only."""
        return self._num("feature_payload_bytes", int, 0)

    @property
    def feature_frame_bytes(self) -> int:
        return self._num("feature_frame_bytes", int, 0)

    @property
    def payload_bytes(self) -> int:
        """Infrastructure node: the payload of the feature it sent."""
        return self._num("payload_bytes", int, 0)

    @property
    def frame_bytes(self) -> int:
        """Infrastructure node: the feature message's data (signature included)."""
        return self._num("frame_bytes", int, 0)

    @property
    def signature_bytes(self) -> int:
        return self._num("signature_bytes", int, 0)

    @property
    def timings_ms(self) -> dict[str, float]:
        return {k: self._num(k, float, 0.0) for k in self.values if k.endswith("_ms")}


def read_frame_diagnostics(msg: DiagnosticArray, node: str) -> FrameDiagnostics | None:
    """The typed record of `node` in one DiagnosticArray, None if it holds no status of that node."""
    for s in msg.status:
        if s.name == node:
            return FrameDiagnostics(node, stamp_to_ns(msg.header.stamp), Level(s.level[0] if isinstance(s.level, bytes)
                                    else int(s.level)), s.message, {kv.key: kv.value for kv in s.values})
    return None
