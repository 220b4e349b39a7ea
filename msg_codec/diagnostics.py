"""/diagnostics for the nodes (ARCHITECTURE.md §3: latency, bytes, infra feature age, fused or vehicle-only).

One DiagnosticArray with one DiagnosticStatus per call. Numbers become repr(float) / str(int) strings so a reader
gets them back exactly; `diagnostic_values` is the inverse for tests and tools.
"""
from __future__ import annotations

from enum import IntEnum

from diagnostic_msgs.msg import DiagnosticArray, DiagnosticStatus, KeyValue

from msg_codec.camera import ns_to_stamp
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
