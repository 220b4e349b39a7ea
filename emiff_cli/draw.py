"""Pictures for the demo: a bird's-eye view per frame (GT and detections over the voxel range) and a strip
of the two camera views with the boxes projected (K · E, docs/architecture.md#topics-frames-and-stamps). opencv only.

Boxes are (N, 7) in vehicle_lidar (emiff_core/geometry/boxes.py). In the BEV picture x (forward) points up
and y (left) points left, as seen from above; the box's front edge (DAIR corners 0-1) is drawn thicker.
"""
from __future__ import annotations

import cv2
import numpy as np

from emiff_core.geometry.boxes import corners_dair
from emiff_core.geometry.transforms import project

GT_BGR = (60, 200, 60)
DET_BGR = (40, 40, 230)
GRID_BGR = (70, 70, 70)
TEXT_BGR = (230, 230, 230)
MIN_DEPTH_M = 0.5     # corners closer than this to the camera plane are not drawn (they would blow up)
# the 12 edges of a box in DAIR corner order: bottom 0-3, top 4-7, verticals
EDGES = ((0, 1), (1, 2), (2, 3), (3, 0), (4, 5), (5, 6), (6, 7), (7, 4), (0, 4), (1, 5), (2, 6), (3, 7))


def _bev_px(xy: np.ndarray, x_range, y_range, px_per_m: float) -> np.ndarray:
    """(..., 2) vehicle_lidar (x, y) -> pixel (u, v): u grows to the right (-y), v down (-x)."""
    u = (y_range[1] - xy[..., 1]) * px_per_m
    v = (x_range[1] - xy[..., 0]) * px_per_m
    return np.stack([u, v], -1)


def bev_image(gt_boxes: np.ndarray, det_boxes: np.ndarray, det_scores: np.ndarray,
              point_cloud_range=(0.0, -39.68, -3.08, 92.16, 39.68, 0.76), px_per_m: float = 6.0,
              title: str = "") -> np.ndarray:
    """(H, W, 3) uint8 BGR: 10 m grid over the voxel range, GT in green, detections in red with scores."""
    x0, y0, _, x1, y1, _ = point_cloud_range
    xr, yr = (x0, x1), (y0, y1)
    W, H = int(round((y1 - y0) * px_per_m)), int(round((x1 - x0) * px_per_m))
    img = np.full((H, W, 3), 25, np.uint8)
    for x in np.arange(np.ceil(x0 / 10) * 10, x1 + 1e-9, 10.0):
        (u0, v), (u1, _) = _bev_px(np.array([[x, y1], [x, y0]]), xr, yr, px_per_m)
        cv2.line(img, (int(u0), int(v)), (int(u1), int(v)), GRID_BGR, 1)
        cv2.putText(img, f"{x:.0f}", (2, int(v) - 2), cv2.FONT_HERSHEY_SIMPLEX, 0.35, GRID_BGR, 1)
    for y in np.arange(np.ceil(y0 / 10) * 10, y1 + 1e-9, 10.0):
        (u, v0), (_, v1) = _bev_px(np.array([[x1, y], [x0, y]]), xr, yr, px_per_m)
        cv2.line(img, (int(u), int(v0)), (int(u), int(v1)), GRID_BGR, 1)
    for boxes, color, scores in ((gt_boxes, GT_BGR, None), (det_boxes, DET_BGR, det_scores)):
        boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
        if not len(boxes):
            continue
        px = _bev_px(corners_dair(boxes)[:, :4, :2], xr, yr, px_per_m)   # (N, 4, 2) bottom corners
        for i, quad in enumerate(np.round(px).astype(np.int32)):
            cv2.polylines(img, [quad], True, color, 1, cv2.LINE_AA)
            cv2.line(img, tuple(quad[0]), tuple(quad[1]), color, 2, cv2.LINE_AA)   # front edge
            if scores is not None:
                cv2.putText(img, f"{scores[i]:.2f}", tuple(quad[0] + [3, -3]), cv2.FONT_HERSHEY_SIMPLEX, 0.3,
                            color, 1, cv2.LINE_AA)
    cv2.putText(img, f"{title}  GT green, detections red", (4, H - 6), cv2.FONT_HERSHEY_SIMPLEX, 0.4, TEXT_BGR, 1)
    return img


def draw_boxes_3d(img: np.ndarray, K: np.ndarray, E: np.ndarray, boxes: np.ndarray, color) -> np.ndarray:
    """Draw (N, 7) vehicle_lidar boxes into a camera image (in place) with u = K · E · X; returns img."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    for corners in corners_dair(boxes):                                   # (8, 3)
        uv, depth = project(K, E, corners)
        for a, b in EDGES:
            if depth[a] > MIN_DEPTH_M and depth[b] > MIN_DEPTH_M:
                cv2.line(img, tuple(int(v) for v in np.round(uv[a])), tuple(int(v) for v in np.round(uv[b])),
                         color, 1, cv2.LINE_AA)
    return img


def camera_strip(views: list[tuple[str, np.ndarray, np.ndarray, np.ndarray]], gt_boxes: np.ndarray,
                 det_boxes: np.ndarray, height: int = 270) -> np.ndarray:
    """views: (label, BGR image as stored, K (3, 3), E (4, 4) vehicle_lidar -> camera) per camera ->
    one (height, sum W, 3) strip with GT (green) and detections (red) in each view."""
    tiles = []
    for label, bgr, K, E in views:
        s = height / bgr.shape[0]                    # draw on the resized image: K scales with it
        img = cv2.resize(bgr, (int(round(bgr.shape[1] * s)), height), interpolation=cv2.INTER_AREA)
        K_s = np.diag([s, s, 1.0]) @ np.asarray(K, np.float64)
        draw_boxes_3d(draw_boxes_3d(img, K_s, E, gt_boxes, GT_BGR), K_s, E, det_boxes, DET_BGR)
        cv2.putText(img, label, (6, 18), cv2.FONT_HERSHEY_SIMPLEX, 0.55, TEXT_BGR, 1, cv2.LINE_AA)
        tiles.append(img)
    return np.concatenate(tiles, axis=1)
