"""Anchor-to-GT assignment: MaxIoUAssigner with BboxOverlapsNearest3D (docs/model.md#3d-neck-head-and-losses).

IoU is axis-aligned in BEV after snapping each box's yaw to the nearest of 0 / 90 degrees (the box's
(l, w) footprint is swapped when |yaw| mod π is past π/4). Per anchor: IoU < neg_iou_thr -> negative,
>= pos_iou_thr -> positive (its best GT), in between -> ignored. Then every GT whose best IoU is
>= min_pos_iou also takes every anchor that reaches that best IoU (match_low_quality, gt_max_assign_all).
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import torch
from torch import Tensor

from emiff_core.model.box_coder import limit_period


def nearest_bev(boxes: Tensor) -> Tensor:
    """(N, 7) boxes -> (N, 4) axis-aligned BEV boxes (x_min, y_min, x_max, y_max) after yaw snapping."""
    yaw = limit_period(boxes[:, 6], 0.5, math.pi).abs()
    swap = (yaw > math.pi / 4)[:, None]
    dims = torch.where(swap, boxes[:, [4, 3]], boxes[:, [3, 4]])     # (N, 2) extents along (x, y)
    centre = boxes[:, :2]
    return torch.cat([centre - dims / 2, centre + dims / 2], dim=-1)


def aligned_bev_iou(a: Tensor, b: Tensor) -> Tensor:
    """(N, 4), (M, 4) axis-aligned boxes -> (N, M) IoU (mmdet bbox_overlaps, mode 'iou', no +1)."""
    lt = torch.maximum(a[:, None, :2], b[None, :, :2])
    rb = torch.minimum(a[:, None, 2:], b[None, :, 2:])
    inter = (rb - lt).clamp(min=0).prod(-1)                          # (N, M)
    area_a = (a[:, 2:] - a[:, :2]).prod(-1)
    area_b = (b[:, 2:] - b[:, :2]).prod(-1)
    union = (area_a[:, None] + area_b[None, :] - inter).clamp(min=torch.finfo(a.dtype).eps)
    return inter / union


def nearest_iou(gt: Tensor, anchors: Tensor) -> Tensor:
    """BboxOverlapsNearest3D: (G, 7), (M, 7) -> (G, M)."""
    return aligned_bev_iou(nearest_bev(gt), nearest_bev(anchors))


@dataclass
class Assignment:
    """gt_index (M,) long: -1 ignored, 0 negative, k > 0 positive for GT k-1 (mmdet's assigned_gt_inds)."""
    gt_index: Tensor
    max_iou: Tensor

    @property
    def pos(self) -> Tensor:
        return self.gt_index > 0

    @property
    def neg(self) -> Tensor:
        return self.gt_index == 0


def assign(anchors: Tensor, gt: Tensor, pos_iou_thr: float, neg_iou_thr: float, min_pos_iou: float) -> Assignment:
    """anchors (M, 7), gt (G, 7) -> Assignment over the M anchors."""
    M = anchors.shape[0]
    if gt.shape[0] == 0:
        return Assignment(torch.zeros(M, dtype=torch.long, device=anchors.device), anchors.new_zeros(M))
    overlaps = nearest_iou(gt, anchors)                              # (G, M)
    max_iou, best_gt = overlaps.max(dim=0)                           # per anchor
    gt_best_iou = overlaps.max(dim=1).values                         # per GT
    idx = torch.full((M,), -1, dtype=torch.long, device=anchors.device)
    idx[(max_iou >= 0) & (max_iou < neg_iou_thr)] = 0
    pos = max_iou >= pos_iou_thr
    idx[pos] = best_gt[pos] + 1
    for g in range(gt.shape[0]):                                     # a few GTs per frame; later GTs win ties
        if gt_best_iou[g] >= min_pos_iou:
            idx[overlaps[g] == gt_best_iou[g]] = g + 1
    return Assignment(idx, max_iou)
