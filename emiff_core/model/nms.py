"""Greedy rotated NMS in BEV (docs/model.md#3d-neck-head-and-losses test_cfg use_rotate_nms), numpy.

Boxes are visited by descending score; a box is kept unless its BEV polygon IoU with an already kept
box is > iou_thr (strictly greater, as mmcv nms_rotated). The IoU is the exact rotated-rectangle
IoU of emiff_core.geometry.iou.bev_iou (the same one evaluation uses), not mmcv's kernel.
"""
from __future__ import annotations

from typing import Callable

import numpy as np

IouFn = Callable[[np.ndarray, np.ndarray], np.ndarray]


def upper_bev_iou(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes -> (N, N) BEV IoU with only the pairs i < j filled (the rest 0): all the greedy loop reads.

    The same values as geometry.iou.bev_iou(boxes, boxes) there (the same pairwise polygon code), for less
    than half the work: the diagonal and the lower triangle are not computed, nor any pair whose
    circumscribed circles do not meet."""
    from emiff_core.geometry.iou import candidate_pairs, canonical_from_boxes, paired_iou_corners
    c = canonical_from_boxes(boxes)                                   # (N, 8, 3)
    i, j = candidate_pairs(c[:, :4, :2], c[:, :4, :2])
    up = i < j
    i, j = i[up], j[up]
    out = np.zeros((len(boxes), len(boxes)))
    if len(i):
        out[i, j] = paired_iou_corners(c[i], c[j])[1]
    return out


def rotated_nms(boxes: np.ndarray, scores: np.ndarray, iou_thr: float, iou_fn: IouFn | None = None) -> np.ndarray:
    """boxes (N, 7), scores (N,) -> indices of the kept boxes (K,) int64, highest score first.

    iou_fn(boxes_a (N,7), boxes_b (M,7)) -> (N, M) BEV IoU; default: geometry.iou's exact rotated IoU, on the
    pairs i < j only (upper_bev_iou).
    Equal scores keep their input order (stable sort).
    """
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(boxes) != len(scores):
        raise ValueError(f"rotated_nms: {len(boxes)} boxes but {len(scores)} scores")
    if len(boxes) == 0:
        return np.zeros(0, dtype=np.int64)
    order = np.argsort(-scores, kind="stable")
    ranked = boxes[order]
    iou = upper_bev_iou(ranked) if iou_fn is None else np.asarray(iou_fn(ranked, ranked))  # (N, N) in score order
    suppressed = np.zeros(len(order), dtype=bool)
    keep = []
    for i in range(len(order)):
        if suppressed[i]:
            continue
        keep.append(i)
        suppressed[i + 1:] |= iou[i, i + 1:] > iou_thr
    return order[np.asarray(keep, dtype=np.int64)]
