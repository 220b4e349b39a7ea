"""Greedy rotated NMS in BEV (spec/emiff_model.md §7 test_cfg use_rotate_nms), numpy.

Boxes are visited by descending score; a box is kept unless its BEV polygon IoU with an already kept
box is > iou_thr (strictly greater, as mmcv nms_rotated). The IoU is the exact rotated-rectangle
IoU of emiff_core.geometry.iou.bev_iou (the same one evaluation uses), not mmcv's kernel.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

IouFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def _default_iou() -> IouFn:
    from emiff_core.geometry.iou import bev_iou   # imported here: geometry.iou is another module's file
    return bev_iou


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float, iou_fn: IouFn | None = None) -> np.ndarray:
    """boxes (N, 7), scores (N,) -> indices of the kept boxes (K,) int64, highest score first.

    iou_fn(boxes_a (N,7), boxes_b (M,7)) -> (N, M) BEV IoU; defaults to geometry.iou.bev_iou.
    Equal scores keep their input order (stable sort).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(boxes) != len(scores):
        raise ValueError(f"rotated_nms: {len(boxes)} boxes but {len(scores)} scores")
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    iou_fn = iou_fn or _default_iou()
    order = np.argsort(-scores, kind="stable")
    iou = np.asarray(iou_fn(boxes[order], boxes[order]))             # (N, N) in score order
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed[i + 1:] |= iou[i, i + 1:] > iou_thr
    return order[np.asarray(keep, dtype=np.int64)]
