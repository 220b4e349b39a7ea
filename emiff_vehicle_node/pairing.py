"""Which infrastructure feature goes with which vehicle frame (issue 5), as plain data: no ROS, no torch.

Rule: a vehicle frame takes the NEWEST feature whose stamp is within `max_age_ms` of the vehicle stamp
(either side: in VIC-Sync the infrastructure image may be captured a little after the vehicle one,
docs/architecture.md#the-dair-v2x-c-folder), waiting up to `wait_ms` (from when the frame completed) for one; after that it runs
vehicle-only (f_T = None).
One refinement: a feature that an earlier frame already used is taken only once the wait is over. The
feature captured with a frame is usually still being computed when the vehicle frame completes, and the
previous frame's feature is then also within max_age (10 Hz: 100 ms apart); taking it at once would pair
every frame with its predecessor's feature. So a frame takes a fresh feature as soon as one is there, and
falls back to re-using the newest (already used) one within max_age when wait_ms has passed.
Frames leave in arrival order, each exactly once, so the vehicle node publishes exactly one detections
message per frame, in order. The caller polls `ready(now_ns)` from its callbacks and a timer; nothing blocks.
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass
from typing import Any

NS_PER_MS = 1_000_000


@dataclass(frozen=True)
class Job:
    """A vehicle frame with its decision: the feature (None = vehicle-only) and how long it waited."""
    frame: Any
    stamp_ns: int
    feature: Any | None
    feature_stamp_ns: int | None
    waited_ns: int
    reason: str          # "fused", "fused (re-used feature)", "no feature within max_age after wait", "queue full"


class Pairing:
    def __init__(self, max_age_ms: float, wait_ms: float, feature_capacity: int = 8, max_waiting: int = 4):
        if max_age_ms < 0 or wait_ms < 0 or feature_capacity < 1 or max_waiting < 1:
            raise ValueError(f"Pairing: max_age_ms {max_age_ms}, wait_ms {wait_ms} must be >= 0 and "
                             f"feature_capacity {feature_capacity}, max_waiting {max_waiting} >= 1")
        self.max_age_ns = int(max_age_ms * NS_PER_MS)
        self.wait_ns = int(wait_ms * NS_PER_MS)
        self._features: deque[list] = deque(maxlen=int(feature_capacity))   # [stamp, feature, used]
        self._waiting: deque[tuple[Any, int, int]] = deque()               # (frame, stamp, arrived)
        self.max_waiting = int(max_waiting)

    def add_feature(self, stamp_ns: int, feature: Any) -> None:
        """Keep the last `feature_capacity` features (the oldest falls out)."""
        self._features.append([int(stamp_ns), feature, False])

    def add_frame(self, frame: Any, stamp_ns: int, now_ns: int) -> None:
        self._waiting.append((frame, int(stamp_ns), int(now_ns)))

    def best_feature(self, stamp_ns: int, fresh_only: bool) -> list | None:
        """The newest [stamp, feature, used] with |stamp_ns - stamp| <= max_age (unused ones only if asked)."""
        ok = [e for e in self._features if abs(stamp_ns - e[0]) <= self.max_age_ns and not (fresh_only and e[2])]
        return max(ok, key=lambda e: e[0]) if ok else None

    def ready(self, now_ns: int) -> list[Job]:
        """Frames decided by now, oldest first. A frame behind an undecided one waits its turn (order)."""
        out = []
        while self._waiting:
            frame, stamp, arrived = self._waiting[0]
            waited = max(int(now_ns) - arrived, 0)
            overdue = waited >= self.wait_ns or len(self._waiting) > self.max_waiting
            best = self.best_feature(stamp, fresh_only=True) or (self.best_feature(stamp, False) if overdue else None)
            if best is not None:
                out.append(Job(frame, stamp, best[1], best[0], waited, "fused (re-used feature)" if best[2] else "fused"))
                best[2] = True
            elif overdue:
                why = "no feature within max_age after wait" if waited >= self.wait_ns else "queue full"
                out.append(Job(frame, stamp, None, None, waited, why))
            else:
                break
            self._waiting.popleft()
        return out

    def waiting(self) -> int:
        return len(self._waiting)
