"""Label dicts in the DAIR-V2X-C schemas (docs/architecture.md#the-dair-v2x-c-folder), computed from the scene and the pixels.

3D numbers are exact (boxes at the label's own timestamp, mapped through the same poses the calibration
files are written from). 2D numbers come from the rendered view: `2d_box` is the projected box clipped to
the image, `occluded_state` compares the car's visible pixels in the instance mask with that projected
area, `truncated_state` says which image border the projection crosses.
"""
from __future__ import annotations

import cv2
import numpy as np

from emiff_core.geometry.boxes import boxes_from_dair_corners, corners_dair, wrap_angle
from emiff_core.geometry.transforms import transform_points
from replay.synthetic.render import FACES, _clip_near, _clip_rect

_BOTTOM = (0, 1, 2, 3)


def box_hull(c_cam: np.ndarray, K: np.ndarray) -> np.ndarray | None:
    """(8,3) camera-frame corners -> (n,2) pixel points of the near-clipped box outline, or None if behind."""
    pts = []
    for quad in FACES + (_BOTTOM,):
        P = _clip_near(c_cam[list(quad)])
        if len(P):
            pts.append(P[:, :2] / P[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]])
    if not pts:
        return None
    uv = np.concatenate(pts).astype(np.float32)
    return cv2.convexHull(uv)[:, 0].astype(np.float64)


def view_stats(c_cam: np.ndarray, K: np.ndarray, W: int, H: int, visible_px: int) -> dict | None:
    """2D fields of one car in one view, or None when its projection misses the image."""
    hull = box_hull(c_cam, K)
    if hull is None:
        return None
    inside = _clip_rect(hull, 0.0, W - 1.0, H - 1.0)
    if len(inside) < 3:
        return None
    area = max(float(cv2.contourArea(inside.astype(np.float32))), 1.0)
    occl = 1.0 - min(visible_px / area, 1.0)
    horiz = hull[:, 0].min() < 0 or hull[:, 0].max() > W - 1
    vert = hull[:, 1].min() < 0 or hull[:, 1].max() > H - 1
    centre = c_cam.mean(0)
    return {"2d_box": {"xmin": inside[:, 0].min(), "ymin": inside[:, 1].min(),
                       "xmax": inside[:, 0].max(), "ymax": inside[:, 1].max()},
            "truncated_state": 1 if horiz else 2 if vert else 0,
            "occluded_state": 0 if occl < 0.1 else 1 if occl < 0.5 else 2,
            "ray_angle": float(np.arctan2(centre[0], centre[2])), "visible_px": int(visible_px)}


def _alpha(box_sensor: np.ndarray, T_cam_sensor: np.ndarray, ray_angle: float) -> float:
    """KITTI-style observation angle: rotation_y in the camera minus the viewing ray angle."""
    h = T_cam_sensor[:3, :3] @ [np.cos(box_sensor[6]), np.sin(box_sensor[6]), 0.0]
    return float(wrap_angle(-np.arctan2(h[2], h[0]) - ray_angle))


def _r(x: float, nd: int = 6) -> float:
    return round(float(x), nd)


def single_label(kind: str, box: np.ndarray, stats: dict | None, T_cam_sensor: np.ndarray) -> dict:
    """One object of label/camera, label/lidar or label/virtuallidar: (7,) box in the sensor frame."""
    st = stats or {"2d_box": {"xmin": 0.0, "ymin": 0.0, "xmax": 0.0, "ymax": 0.0}, "truncated_state": 0,
                   "occluded_state": 0, "ray_angle": float(np.arctan2(*(T_cam_sensor[:3, :3] @ box[:3]
                                                                          + T_cam_sensor[:3, 3])[[0, 2]]))}
    return {"type": kind, "truncated_state": st["truncated_state"], "occluded_state": st["occluded_state"],
            "alpha": _r(_alpha(box, T_cam_sensor, st["ray_angle"]), 4),
            "2d_box": {k: _r(v, 3) for k, v in st["2d_box"].items()},
            "3d_dimensions": {"h": _r(box[5]), "w": _r(box[4]), "l": _r(box[3])},
            "3d_location": {"x": _r(box[0]), "y": _r(box[1]), "z": _r(box[2])},
            "rotation": _r(wrap_angle(box[6]))}


def boxes_in(T_sensor_L: np.ndarray, boxes_L: np.ndarray) -> np.ndarray:
    """(M,7) boxes in L -> (M,7) in a sensor frame (roll/pitch of the sensor dropped, boxes.py)."""
    return boxes_from_dair_corners(transform_points(T_sensor_L, corners_dair(boxes_L)))


def coop_label(kind: str, box_L: np.ndarray, T_world_L: np.ndarray, stats: dict | None,
               T_cam_L: np.ndarray, delta) -> dict:
    """One object of cooperative/label_world: world_8_points (the only 3D field the toolkit trusts, docs/architecture.md#the-dair-v2x-c-folder)
    plus 3d_location / rotation of the same box in world and the vehicle-image 2D fields."""
    w8 = transform_points(T_world_L, corners_dair(box_L)[0])                      # (8,3) DAIR order
    lab = single_label(kind, boxes_from_dair_corners(w8[None])[0], stats, T_cam_L @ np.linalg.inv(T_world_L))
    lab["world_8_points"] = [[_r(v) for v in p] for p in w8]
    lab["system_error_offset"] = "" if delta is None else {"delta_x": delta[0], "delta_y": delta[1]}
    return lab
