"""Head losses (docs/model.md#3d-neck-head-and-losses), each a sum over anchors divided by num_pos.

cls: sigmoid focal loss (γ 2, α 0.25, weight 1) over positives and negatives (ignored anchors weight 0);
bbox: SmoothL1 (β 1/9, weight 2) on positives, the yaw channel replaced by the sin-difference;
dir: cross-entropy over 2 bins (weight 0.2) on positives.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

FOCAL_GAMMA = 2.0
FOCAL_ALPHA = 0.25
CLS_WEIGHT = 1.0
SMOOTH_L1_BETA = 1.0 / 9.0
BBOX_WEIGHT = 2.0
DIR_WEIGHT = 0.2


def sigmoid_focal_loss(logits: Tensor, targets: Tensor, weights: Tensor, avg_factor: float) -> Tensor:
    """logits, targets (0/1 float), weights: (M,) -> scalar (mmdet py_sigmoid_focal_loss, one class)."""
    p = logits.sigmoid()
    pt = (1 - p) * targets + p * (1 - targets)                       # probability of the wrong answer
    focal = (FOCAL_ALPHA * targets + (1 - FOCAL_ALPHA) * (1 - targets)) * pt.pow(FOCAL_GAMMA)
    loss = F.binary_cross_entropy_with_logits(logits, targets, reduction="none") * focal
    return CLS_WEIGHT * (loss * weights).sum() / avg_factor


def add_sin_difference(pred: Tensor, target: Tensor) -> tuple[Tensor, Tensor]:
    """Replace the yaw channel so that SmoothL1(a, b) acts on sin(a - b) = sin a cos b - cos a sin b."""
    a, b = pred[..., 6:7], target[..., 6:7]
    pred = torch.cat([pred[..., :6], torch.sin(a) * torch.cos(b), pred[..., 7:]], dim=-1)
    target = torch.cat([target[..., :6], torch.cos(a) * torch.sin(b), target[..., 7:]], dim=-1)
    return pred, target


def smooth_l1_loss(pred: Tensor, target: Tensor, avg_factor: float) -> Tensor:
    """pred, target (P, 7), positives only -> scalar."""
    diff = (pred - target).abs()
    loss = torch.where(diff < SMOOTH_L1_BETA, 0.5 * diff ** 2 / SMOOTH_L1_BETA, diff - 0.5 * SMOOTH_L1_BETA)
    return BBOX_WEIGHT * loss.sum() / avg_factor


def direction_loss(logits: Tensor, target: Tensor, avg_factor: float) -> Tensor:
    """logits (P, 2), target (P,) long -> scalar."""
    return DIR_WEIGHT * F.cross_entropy(logits, target, reduction="sum") / avg_factor
