"""The box layout of the whole project, defined once.

A box is a row (x, y, z, l, w, h, yaw) in `vehicle_lidar` (x forward, y left, z up), metres and radians:
  (x, y, z)  geometric centre of the box (not the bottom),
  l          extent along the heading, w across it, h vertical,
  yaw_rad    rotation about +z, counter-clockwise from +x toward +y; 0 means the length lies along +x.

Two corner orders are in use (docs/architecture.md):

  DAIR order (`get_3d_8points`, `world_8_points` labels)      mmdet3d order (submission files `boxes_3d`)
  seen from above, yaw = 0 (x up the page, y to the left):    index bits over (dx, dy, dz) with origin
                                                              (0.5, 0.5, 0): 000, 001, 011, 010, 100, 101, 111, 110
        0 ------- 1      (+x, +w/2) .. (+x, -w/2)
        |         |                                           i.e. c0 = (-l/2, -w/2, bottom), c1 = (-l/2, -w/2, top),
        3 ------- 2      (-x, +w/2) .. (-x, -w/2)                  c3 = (-l/2, +w/2, bottom), c4 = (+l/2, -w/2, bottom)
  corners 0-3 bottom, 4-7 top (4 above 0, ...).

The box's length axis runs from corner 3 to corner 0 in DAIR order, so yaw = atan2(y0 - y3, x0 - x3).
"""
from __future__ import annotations

import numpy as np

BOX_DIM = 7  # (x, y, z, l, w, h, yaw)

# unit corners in the box frame, in units of (l, w, h), about the geometric centre
_DAIR_UNIT = np.array([
    [0.5, 0.5, -0.5], [0.5, -0.5, -0.5], [-0.5, -0.5, -0.5], [-0.5, 0.5, -0.5],
    [0.5, 0.5, 0.5], [0.5, -0.5, 0.5], [-0.5, -0.5, 0.5], [-0.5, 0.5, 0.5],
])
_MMDET3D_UNIT = np.array([
    [-0.5, -0.5, -0.5], [-0.5, -0.5, 0.5], [-0.5, 0.5, 0.5], [-0.5, 0.5, -0.5],
    [0.5, -0.5, -0.5], [0.5, -0.5, 0.5], [0.5, 0.5, 0.5], [0.5, 0.5, -0.5],
])


def _corners(boxes: np.ndarray, unit: np.ndarray) -> np.ndarray:
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, BOX_DIM)
    local = unit[None] * boxes[:, None, 3:6]                       # (N, 8, 3)
    c, s = np.cos(boxes[:, 6]), np.sin(boxes[:, 6])
    x = local[..., 0] * c[:, None] - local[..., 1] * s[:, None]
    y = local[..., 0] * s[:, None] + local[..., 1] * c[:, None]
    return np.stack([x, y, local[..., 2]], axis=-1) + boxes[:, None, :3]


def corners_dair(boxes: np.ndarray) -> np.ndarray:
    """(N,7) boxes -> (N,8,3) corners in DAIR `get_3d_8points` order."""
    return _corners(boxes, _DAIR_UNIT)


def corners_mmdet3d(boxes: np.ndarray) -> np.ndarray:
    """(N,7) boxes -> (N,8,3) corners in mmdet3d order (the submission format)."""
    return _corners(boxes, _MMDET3D_UNIT)


def boxes_from_dair_corners(corners: np.ndarray) -> np.ndarray:
    """(N,8,3) corners in DAIR order -> (N,7) boxes.

    Centre: mid of corners 0/2 in x, y and of 0/4 in z; yaw from corner 3 to corner 0; roll and pitch
    (present when world corners are mapped into a tilted vehicle frame) are dropped, as the official
    converter does (docs/model.md#calibration-and-labels).
    """
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 8, 3)
    centre_xy = (c[:, 0, :2] + c[:, 2, :2]) / 2
    centre_z = (c[:, 0, 2] + c[:, 4, 2]) / 2
    l = np.linalg.norm(c[:, 0] - c[:, 3], axis=-1)
    w = np.linalg.norm(c[:, 0] - c[:, 1], axis=-1)
    h = np.linalg.norm(c[:, 0] - c[:, 4], axis=-1)
    yaw = np.arctan2(c[:, 0, 1] - c[:, 3, 1], c[:, 0, 0] - c[:, 3, 0])
    return np.stack([centre_xy[:, 0], centre_xy[:, 1], centre_z, l, w, h, yaw], axis=-1)


def wrap_angle(a: np.ndarray) -> np.ndarray:
    """Wrap radians to [-pi, pi)."""
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi
