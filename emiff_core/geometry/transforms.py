"""4x4 affine transforms, float64 end to end (world translations are in the thousands of metres).

Calibration is used exactly as released (docs/dataset.md): the 3x3 part of a map is a rotation only in
most files (the released infrastructure `virtuallidar_to_camera` is not one), so every inverse here is a
true inverse, never a transpose.

Naming: `T_a_b` maps points from frame b into frame a (p_a = T_a_b @ p_b), so
T_world_vehicle_lidar is the pose of the vehicle LiDAR in the world, and
T_a_b @ T_b_c = T_a_c. DAIR-V2X calibration files store "X_to_Y" maps, i.e. T_Y_X.
"""
from __future__ import annotations

import numpy as np


def make_T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    """(3,3) rotation and (3,) or (3,1) translation -> (4,4) float64."""
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = np.asarray(R, dtype=np.float64).reshape(3, 3)
    T[:3, 3] = np.asarray(t, dtype=np.float64).reshape(3)
    return T


def inv_T(T: np.ndarray) -> np.ndarray:
    """Inverse of an affine (4,4) map p' = A p + t: (A^-1, -A^-1 t). A need not be a rotation."""
    T = np.asarray(T, dtype=np.float64)
    A_inv = np.linalg.inv(T[:3, :3])
    out = np.eye(4, dtype=np.float64)
    out[:3, :3] = A_inv
    out[:3, 3] = -A_inv @ T[:3, 3]
    return out


def transform_points(T: np.ndarray, pts: np.ndarray) -> np.ndarray:
    """Apply a (4,4) map to (..., 3) points."""
    pts = np.asarray(pts, dtype=np.float64)
    return pts @ T[:3, :3].T + T[:3, 3]


def project(K: np.ndarray, T_cam_src: np.ndarray, pts: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Project (N,3) points of frame src into pixels: returns uv (N,2) and depth (N,).

    u = P0·X / P2·X with P = K·[R|t] (docs/architecture.md#frames-and-calibration); callers keep only depth > 0.
    """
    cam = transform_points(T_cam_src, pts)
    depth = cam[:, 2]
    uvw = cam @ np.asarray(K, dtype=np.float64).T
    with np.errstate(divide="ignore", invalid="ignore"):
        uv = uvw[:, :2] / uvw[:, 2:3]
    return uv, depth


def rotation_zyx(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(yaw) · Ry(pitch) · Rx(roll), radians: the usual vehicle yaw-pitch-roll convention."""
    cz, sz, cy, sy, cx, sx = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch), np.cos(roll), np.sin(roll)
    Rz = np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]])
    Ry = np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])
    Rx = np.array([[1, 0, 0], [0, cx, -sx], [0, sx, cx]])
    return Rz @ Ry @ Rx
