"""Typed hand-offs between the DAIR-V2X-C reader and everything that consumes it.

Frames and naming as in emiff_core/geometry/transforms.py (T_a_b maps b -> a), boxes as in
emiff_core/geometry/boxes.py. Everything geometric is float64, calibration exactly as released (affine
maps, true inverses; docs/dataset.md).
"""
from __future__ import annotations

from dataclasses import dataclass
from pathlib import Path

import numpy as np


@dataclass(frozen=True)
class CameraCalib:
    """One camera of one frame: intrinsics, distortion, image size and its optical-frame pose in `world`."""
    K: np.ndarray              # (3,3) cam_K
    D: np.ndarray              # (5,) cam_D, plumb_bob (never used for projection, as in the toolkit)
    width: int                 # pixels of the JPEG as stored
    height: int
    T_world_cam: np.ndarray    # (4,4) camera optical frame -> world, affine as released (the released
                               # infrastructure camera is not rigid: det ~1/0.81; docs/dataset.md)


@dataclass(frozen=True)
class PairSample:
    """One cooperative pair (VIC-Sync, or VIC-Async-k with an earlier infrastructure frame)."""
    vehicle_id: str                    # 6-digit vehicle frame id (names the cooperative label)
    infra_id: str                      # 6-digit infrastructure frame id
    vehicle_image: Path                # absolute path of the vehicle JPEG
    infra_image: Path
    vehicle_stamp_us: int              # image_timestamp, microseconds
    infra_stamp_us: int
    vehicle_cam: CameraCalib
    infra_cam: CameraCalib             # T_world_cam has the system error offset applied
    T_world_vehicle_lidar: np.ndarray  # (4,4) novatel_to_world ∘ lidar_to_novatel
    system_error_offset: tuple[float, float]  # (delta_x, delta_y) m, as applied to the infra pose
    gt_corners_world: np.ndarray       # (N,8,3) world_8_points of the car superclass, zero-size skipped
    gt_boxes: np.ndarray               # (N,7) the same boxes in vehicle_lidar (geometry/boxes.py layout)
    gt_types: tuple[str, ...]          # original type strings, e.g. ("Car", "van", ...)
    time_diff_ms: float = 0.0          # VIC-Async-k: vehicle-frame infra stamp minus used infra stamp

    @property
    def E_v(self) -> np.ndarray:
        """(4,4) vehicle_lidar -> vehicle camera."""
        return np.linalg.inv(self.vehicle_cam.T_world_cam) @ self.T_world_vehicle_lidar

    @property
    def E_i(self) -> np.ndarray:
        """(4,4) vehicle_lidar -> infrastructure camera (vehicle LiDAR -> world -> infra camera)."""
        return np.linalg.inv(self.infra_cam.T_world_cam) @ self.T_world_vehicle_lidar

    @property
    def P_v(self) -> np.ndarray:
        """(3,4) projection of homogeneous vehicle_lidar points into the vehicle image: K_v · E_v[:3]."""
        return self.vehicle_cam.K @ self.E_v[:3]

    @property
    def P_i(self) -> np.ndarray:
        """(3,4) projection into the infrastructure image: K_i · E_i[:3] (docs/architecture.md#frames-and-calibration)."""
        return self.infra_cam.K @ self.E_i[:3]
