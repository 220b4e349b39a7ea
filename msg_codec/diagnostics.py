"""/diagnostics for the nodes (ARCHITECTURE.md §3: latency, bytes, infra feature age, fused or vehicle-only).

One DiagnosticArray with one DiagnosticStatus per call. Numbers become repr(float) / str(int) strings so a reader
gets them back exactly; `diagnostic_values` is the inverse. The per-frame records the two nodes publish are read
back typed with `read_frame_diagnostics` (the key/value strings stay the wire format of diagnostic_msgs).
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

    def count(self, key: str) -> int:
        return self._num(key, int, 0)

    @property
    def fused(self) -> bool:
        return self.values.get("fused") == "1"

    @property
    def reason(self) -> str:
        return self.values.get("reason", "")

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
    def timings_ms(self) -> dict[str, float]:
        return {k: self._num(k, float, 0.0) for k in self.values if k.endswith("_ms")}


def read_frame_diagnostics(msg: DiagnosticArray, node: str) -> FrameDiagnostics | None:
    """The typed record of `node` in one DiagnosticArray, None if it holds no status of that node."""
    for s in msg.status:
        if s.name == node:
            return FrameDiagnostics(node, stamp_to_ns(msg.header.stamp), Level(s.level[0] if isinstance(s.level, bytes)
                                    else int(s.level)), s.message, {kv.key: kv.value for kv in s.values})
    return None
