"""A vehicle frame from what a car publishes, as plain data (no ROS, no torch): docs/nodes.md, "Poses".

- The image is the trigger. Its camera_info is the latest one received (intrinsics are static).
- The vehicle pose (T_world<-vehicle_lidar) is looked up at the image stamp in a bounded buffer of the
  localization stream (msg_codec/pose_buffer.py): exact, or interpolated between neighbours at most
  `max_pose_gap_ms` apart. A frame whose stamp is newer than every pose waits (up to `pose_wait_ms`) for
  the next pose.
- The camera mounting M = T_vehicle_lidar<-vehicle_camera is static: each camera pose message is composed
  with the vehicle pose of its stamp (the same lookup), M = inv(T_world<-vehicle_lidar) · T_world<-camera,
  and a frame uses the mounting of its own stamp if there is one, else the newest older one, else the
  newest. One camera pose is enough; a replay that sends one per frame keeps it exact per frame.
  The frame's camera pose is then T_world<-vehicle_lidar(t) · M.

Frames leave in arrival order; one that cannot be completed is skipped with a reason (one log line).
"""
from __future__ import annotations

from collections import deque
from dataclasses import dataclass

import numpy as np

from msg_codec.pose_buffer import PoseBuffer

NS_PER_MS = 1_000_000
KEEP_MOUNTS = 8


@dataclass(frozen=True)
class VehicleFrame:
    jpeg: bytes
    K: np.ndarray                       # (3, 3) float64
    T_world_camera: np.ndarray          # (4, 4) float64
    T_world_vehicle_lidar: np.ndarray   # (4, 4) float64
    stamp_ns: int
    pose_status: str                    # "exact" | "interpolated"
    pose_gap_ns: int


@dataclass(frozen=True)
class Skipped:
    stamp_ns: int
    reason: str


class FrameAssembler:
    def __init__(self, pose_capacity: int, max_pose_gap_ms: float, pose_wait_ms: float, max_waiting: int = 4):
        self.poses = PoseBuffer(pose_capacity, int(max_pose_gap_ms * NS_PER_MS))
        self.pose_wait_ns = int(pose_wait_ms * NS_PER_MS)
        self.max_waiting = int(max_waiting)
        self.K: np.ndarray | None = None
        self._camera: dict[int, np.ndarray] = {}       # camera poses waiting for the vehicle pose of their stamp
        self._mounts: dict[int, np.ndarray] = {}       # stamp -> M (the last KEEP_MOUNTS)
        self._waiting: deque[tuple[int, bytes, int]] = deque()   # (stamp, jpeg, arrived_ns)

    def set_max_pose_gap_ms(self, ms: float) -> None:
        self.poses.max_gap_ns = int(ms * NS_PER_MS)

    def set_pose_wait_ms(self, ms: float) -> None:
        self.pose_wait_ns = int(ms * NS_PER_MS)

    def set_info(self, K: np.ndarray) -> None:
        self.K = np.asarray(K, np.float64)

    def add_pose(self, stamp_ns: int, T_world_vehicle_lidar: np.ndarray) -> None:
        self.poses.add(stamp_ns, T_world_vehicle_lidar)

    def add_camera_pose(self, stamp_ns: int, T_world_camera: np.ndarray) -> None:
        self._camera[int(stamp_ns)] = np.asarray(T_world_camera, np.float64)
        while len(self._camera) > KEEP_MOUNTS:
            del self._camera[min(self._camera)]

    def add_image(self, stamp_ns: int, jpeg: bytes, now_ns: int) -> None:
        self._waiting.append((int(stamp_ns), jpeg, int(now_ns)))

    def waiting(self) -> int:
        return len(self._waiting)

    def _resolve_mounts(self) -> None:
        for stamp in sorted(self._camera):
            found = self.poses.lookup(stamp)
            if found.status == "wait":
                continue
            T_cam = self._camera.pop(stamp)
            if found.T is not None:
                self._mounts[stamp] = np.linalg.inv(found.T) @ T_cam
                while len(self._mounts) > KEEP_MOUNTS:
                    del self._mounts[min(self._mounts)]

    def mount_for(self, stamp_ns: int) -> np.ndarray | None:
        if not self._mounts:
            return None
        older = [s for s in self._mounts if s <= stamp_ns]
        return self._mounts[max(older) if older else max(self._mounts)]

    def ready(self, now_ns: int) -> tuple[list[VehicleFrame], list[Skipped]]:
        """Frames complete by now (oldest first) and frames given up, with why."""
        self._resolve_mounts()
        done, skipped = [], []
        while self._waiting:
            stamp, jpeg, arrived = self._waiting[0]
            found = self.poses.lookup(stamp)
            mount = self.mount_for(stamp)
            if found.T is not None and mount is not None and self.K is not None:
                done.append(VehicleFrame(jpeg, self.K, found.T @ mount, found.T, stamp, found.status, found.gap_ns))
            elif found.status in ("too_old", "gap"):
                skipped.append(Skipped(stamp, self._why(found)))
            elif now_ns - arrived >= self.pose_wait_ns or len(self._waiting) > self.max_waiting:
                full = "" if now_ns - arrived >= self.pose_wait_ns else f" (and {self.max_waiting} newer images wait)"
                skipped.append(Skipped(stamp, self._missing(found.T is None, mount is None) + full))
            else:
                break
            self._waiting.popleft()
        return done, skipped

    def _why(self, found) -> str:
        if found.status == "gap":
            return (f"the vehicle poses around the image stamp are {found.gap_ns / 1e6:.1f} ms apart, more than "
                    f"max_pose_gap_ms {self.poses.max_gap_ns / 1e6:g}")
        return f"the image stamp is older than every vehicle pose kept ({len(self.poses)} poses)"

    def _missing(self, no_pose: bool, no_mount: bool) -> str:
        what = [w for w, missing in (("a vehicle pose at or after the image stamp", no_pose),
                                     ("a camera mounting (a camera pose with a vehicle pose at its stamp)", no_mount),
                                     ("camera_info", self.K is None)) if missing]
        return f"no {' and no '.join(what)} within pose_wait_ms {self.pose_wait_ns / 1e6:g}"
