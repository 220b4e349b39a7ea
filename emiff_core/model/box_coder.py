"""Box coder DeltaXYZWLHRBBoxCoder and the direction-bin helpers (docs/model.md#3d-neck-head-and-losses).

Boxes are ours, (x, y, z, l, w, h, yaw) with centre z, so the official "z + h/2" shift is already done.
Targets: (dx/d, dy/d, dz/ha, log(l/la), log(w/wa), log(h/ha), yaw - yaw_a), d = sqrt(la^2 + wa^2).
"""
from __future__ import annotations

import math

import torch
from torch import Tensor

DIR_OFFSET = -math.pi / 2    # Anchor3DHead dir_offset (docs/model.md#3d-neck-head-and-losses)
DIR_LIMIT_OFFSET = 0.0       # Anchor3DHead dir_limit_offset
NUM_DIR_BINS = 2


def limit_period(val: Tensor, offset: float = 0.5, period: float = math.pi) -> Tensor:
    """Shift val into [-offset * period, (1 - offset) * period) (mmdet3d limit_period)."""
    return val - torch.floor(val / period + offset) * period


def encode(anchors: Tensor, boxes: Tensor) -> Tensor:
    """anchors, boxes (..., 7) -> regression targets (..., 7)."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    xg, yg, zg, lg, wg, hg, rg = boxes.unbind(-1)
    d = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([(xg - xa) / d, (yg - ya) / d, (zg - za) / ha,
                        torch.log(lg / la), torch.log(wg / wa), torch.log(hg / ha), rg - ra], dim=-1)


def decode(anchors: Tensor, deltas: Tensor) -> Tensor:
    """anchors (..., 7), deltas (..., 7) -> boxes (..., 7); the inverse of encode."""
    xa, ya, za, la, wa, ha, ra = anchors.unbind(-1)
    xt, yt, zt, lt, wt, ht, rt = deltas.unbind(-1)
    d = torch.sqrt(la ** 2 + wa ** 2)
    return torch.stack([xt * d + xa, yt * d + ya, zt * ha + za,
                        torch.exp(lt) * la, torch.exp(wt) * wa, torch.exp(ht) * ha, rt + ra], dim=-1)


def direction_target(yaw: Tensor) -> Tensor:
    """Direction bin of a GT yaw: floor(limit_period(yaw - dir_offset, 0, 2π) / π), in {0, 1} (docs/model.md#3d-neck-head-and-losses)."""
    off = limit_period(yaw - DIR_OFFSET, DIR_LIMIT_OFFSET, 2 * math.pi)
    return torch.clamp(torch.floor(off / (2 * math.pi / NUM_DIR_BINS)).long(), 0, NUM_DIR_BINS - 1)


def yaw_with_direction(yaw: Tensor, dir_bin: Tensor) -> Tensor:
    """Decoded yaw made to agree with the predicted direction bin, returned in (-π, π].

    Official: θ = limit_period(θ - off, 0, π) + off + π·dir (docs/model.md#3d-neck-head-and-losses); bin 0 gives [-π/2, π/2), bin 1
    [π/2, 3π/2). The last step wraps to (-π, π] (the same box; our boxes keep yaw in one period).
    """
    yaw = limit_period(yaw - DIR_OFFSET, DIR_LIMIT_OFFSET, math.pi) + DIR_OFFSET + math.pi * dir_bin.to(yaw.dtype)
    return torch.where(yaw > math.pi, yaw - 2 * math.pi, yaw)
