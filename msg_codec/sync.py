"""Exact-time pairing of several topics by stamp, with a bounded queue (no torch, no rclpy).

message_filters is not on PyPI (spec/ros2_from_pypi.md §7), so this is the small ExactTime policy the nodes
need: every replay topic of one side and frame carries the same stamp (ARCHITECTURE.md §3), so a frame is
complete when each key has a message with that stamp.

    sync = ExactTimeSync(("image", "info", "pose"), queue_size=10)
    done = sync.add("image", stamp_ns, msg)      # None, or a Matched set once all keys have that stamp

Dropping (STYLE.md §8: counted, and the caller logs): when a set completes, every older incomplete stamp
is given up (messages arrive in stamp order per topic, so an older set can no longer complete); when more
than `queue_size` stamps are pending, the oldest is given up. A second message of one key at the same stamp
replaces the first and is counted in `duplicates`. Thread-safe (a lock), so any executor may call it.
"""
from __future__ import annotations

import threading
from dataclasses import dataclass
from typing import Any, Sequence


@dataclass(frozen=True)
class Matched:
    """One complete set: the common stamp and key -> message."""
    stamp_ns: int
    items: dict[str, Any]

    def __getitem__(self, key: str) -> Any:
        return self.items[key]


class ExactTimeSync:
    def __init__(self, keys: Sequence[str], queue_size: int = 10):
        keys = tuple(keys)
        if len(keys) < 1 or len(set(keys)) != len(keys):
            raise ValueError(f"ExactTimeSync keys {keys!r}: expected one or more distinct names")
        if int(queue_size) < 1:
            raise ValueError(f"ExactTimeSync queue_size {queue_size}: expected >= 1")
        self.keys = keys
        self.queue_size = int(queue_size)
        self._pending: dict[int, dict[str, Any]] = {}   # stamp -> key -> message (insertion = arrival order)
        self._lock = threading.Lock()
        self.matched = 0
        self.dropped = 0          # incomplete stamps given up
        self.duplicates = 0       # same key, same stamp, received again
        self.last_dropped: list[tuple[int, tuple[str, ...]]] = []  # (stamp, keys it had) of the last add()

    def add(self, key: str, stamp_ns: int, item: Any) -> Matched | None:
        """Add one message; returns the complete set for `stamp_ns` when this message completes it."""
        if key not in self.keys:
            raise KeyError(f"ExactTimeSync: unknown key {key!r}; expected one of {self.keys}")
        stamp = int(stamp_ns)
        with self._lock:
            self.last_dropped = []
            slot = self._pending.setdefault(stamp, {})
            if key in slot:
                self.duplicates += 1
            slot[key] = item
            if len(slot) == len(self.keys):
                del self._pending[stamp]
                self._drop(lambda s: s < stamp)
                self.matched += 1
                return Matched(stamp, {k: slot[k] for k in self.keys})
            while len(self._pending) > self.queue_size:
                self._drop_one(min(self._pending))
            return None

    def _drop(self, older) -> None:
        for s in [s for s in self._pending if older(s)]:
            self._drop_one(s)

    def _drop_one(self, stamp: int) -> None:
        had = tuple(self._pending.pop(stamp))
        self.dropped += 1
        self.last_dropped.append((stamp, had))

    def pending(self) -> int:
        with self._lock:
            return len(self._pending)
