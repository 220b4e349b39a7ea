"""A bounded, stamp-ordered buffer of poses and their lookup at any stamp (no ROS, no torch).

A localization source (GNSS/INS, 50-100 Hz) never carries a camera's stamp, so the vehicle node looks the
vehicle pose up at the image stamp: the pose at exactly that stamp if there is one, else the interpolation
between the two neighbours (translation linear, rotation by slerp), provided they are at most `max_gap_ns`
apart. `lookup` says why when it cannot answer:

    "wait"      no pose at or after the stamp yet (the caller waits a little, then gives up)
    "too_old"   the stamp is before the oldest pose kept (the buffer holds `capacity` poses)
    "gap"       the neighbours are further apart than max_gap_ns (a localization dropout)

Poses may arrive out of order; a second pose at the same stamp replaces the first.
"""
from __future__ import annotations

import bisect
from dataclasses import dataclass

import numpy as np

from msg_codec.camera import quat_to_rotation, rotation_to_quat


def interpolate(T0: np.ndarray, T1: np.ndarray, a: float) -> np.ndarray:
    """(4, 4) rigid poses, a in [0, 1] -> T0 at 0, T1 at 1: linear translation, slerp rotation (float64)."""
    q0, q1 = rotation_to_quat(T0[:3, :3]), rotation_to_quat(T1[:3, :3])
    dot = float(np.dot(q0, q1))
    if dot < 0:                       # the shorter way round
        q1, dot = -q1, -dot
    if dot > 0.9995:                  # nearly equal: normalised lerp is exact enough and avoids 0/0
        q = q0 + a * (q1 - q0)
    else:
        theta = np.arccos(dot)
        q = (np.sin((1 - a) * theta) * q0 + np.sin(a * theta) * q1) / np.sin(theta)
    T = np.eye(4)
    T[:3, :3] = quat_to_rotation(q / np.linalg.norm(q))
    T[:3, 3] = (1 - a) * np.asarray(T0[:3, 3], np.float64) + a * np.asarray(T1[:3, 3], np.float64)
    return T


@dataclass(frozen=True)
class Lookup:
    T: np.ndarray | None          # (4, 4) float64 when found
    status: str                   # "exact" | "interpolated" | "wait" | "too_old" | "gap"
    gap_ns: int = 0               # distance between the neighbours used (or that were too far apart)


class PoseBuffer:
    def __init__(self, capacity: int, max_gap_ns: int):
        if int(capacity) < 2 or int(max_gap_ns) < 0:
            raise ValueError(f"PoseBuffer: capacity {capacity} must be >= 2 and max_gap_ns {max_gap_ns} >= 0")
        self.capacity = int(capacity)
        self.max_gap_ns = int(max_gap_ns)
        self._stamps: list[int] = []
        self._poses: list[np.ndarray] = []

    def __len__(self) -> int:
        return len(self._stamps)

    def add(self, stamp_ns: int, T: np.ndarray) -> None:
        stamp = int(stamp_ns)
        i = bisect.bisect_left(self._stamps, stamp)
        if i < len(self._stamps) and self._stamps[i] == stamp:
            self._poses[i] = np.asarray(T, np.float64)
            return
        self._stamps.insert(i, stamp)
        self._poses.insert(i, np.asarray(T, np.float64))
        if len(self._stamps) > self.capacity:
            del self._stamps[0], self._poses[0]

    def newest_ns(self) -> int | None:
        return self._stamps[-1] if self._stamps else None

    def lookup(self, stamp_ns: int) -> Lookup:
        stamp = int(stamp_ns)
        i = bisect.bisect_left(self._stamps, stamp)
        if i < len(self._stamps) and self._stamps[i] == stamp:
            return Lookup(self._poses[i], "exact")
        if i == len(self._stamps):
            return Lookup(None, "wait")
        if i == 0:
            return Lookup(None, "too_old")
        t0, t1 = self._stamps[i - 1], self._stamps[i]
        if t1 - t0 > self.max_gap_ns:
            return Lookup(None, "gap", t1 - t0)
        return Lookup(interpolate(self._poses[i - 1], self._poses[i], (stamp - t0) / (t1 - t0)), "interpolated", t1 - t0)
