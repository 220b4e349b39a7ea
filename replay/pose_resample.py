"""`emiff replay --pose-rate HZ --pose-offset-ms MS`: the vehicle pose as a localization source sends it.

A GNSS/INS runs at 50-100 Hz on its own clock and never carries the camera's stamp. This rebuilds such a
stream from the recorded vehicle poses (one per vehicle image): a grid of stamps `period` apart, shifted
by the offset from the first image of each stretch, with each pose interpolated between the two recorded
neighbours (linear translation, slerp rotation: msg_codec/pose_buffer.py). A stretch is a run of recorded
poses at most MAX_SEGMENT_GAP_S apart (a scene); the grid reaches one period past either end of it
(extrapolated from the nearest two poses), so the first and last images of a scene have a pose on both sides.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np

MAX_SEGMENT_GAP_S = 1.0


@dataclass(frozen=True)
class ResampledPose:
    stamp_ns: int
    data: bytes           # geometry_msgs/msg/PoseStamped CDR


def _segments(stamps: list[int]) -> list[tuple[int, int]]:
    """Index ranges [i, j) of runs whose neighbours are at most MAX_SEGMENT_GAP_S apart."""
    out, start = [], 0
    for i in range(1, len(stamps) + 1):
        if i == len(stamps) or stamps[i] - stamps[i - 1] > MAX_SEGMENT_GAP_S * 1e9:
            out.append((start, i))
            start = i
    return out


def _pose_at(stamps: list[int], poses: list[np.ndarray], s: int) -> np.ndarray:
    """Interpolated (or, past either end, extrapolated) pose at s from one stretch's recorded poses."""
    from msg_codec.pose_buffer import interpolate
    if len(stamps) == 1:
        return poses[0]
    i = int(np.clip(np.searchsorted(stamps, s), 1, len(stamps) - 1))
    t0, t1 = stamps[i - 1], stamps[i]
    return interpolate(poses[i - 1], poses[i], (s - t0) / (t1 - t0))


def resample(messages: list[tuple[int, bytes]], rate_hz: float, offset_ms: float) -> list[ResampledPose]:
    """Recorded (stamp_ns, PoseStamped CDR) in stamp order -> the resampled stream, in stamp order."""
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message, serialize_message
    from msg_codec.camera import pose_msg, pose_to_T
    if rate_hz <= 0:
        raise ValueError(f"--pose-rate {rate_hz}: expected a positive rate in Hz")
    msgs = sorted(messages)
    if not msgs:
        return []
    decoded = [deserialize_message(d, PoseStamped) for _, d in msgs]
    frame_id = decoded[0].header.frame_id
    stamps, poses = [s for s, _ in msgs], [pose_to_T(m) for m in decoded]
    period, offset = int(round(1e9 / rate_hz)), int(round(offset_ms * 1e6))   # integer ns: stamps are ~1.6e18
    out = []
    for i, j in _segments(stamps):
        a, b = stamps[i], stamps[j - 1]
        k = math.ceil((-period - offset) / period)          # the first grid stamp at or after a - period
        while (s := a + offset + k * period) <= b + period:
            T = _pose_at(stamps[i:j], poses[i:j], s)
            out.append(ResampledPose(s, serialize_message(pose_msg(T, s, frame_id))))
            k += 1
    return out
