"""Anchors of the head (docs/model.md#3d-neck-head-and-losses), AlignedAnchor3DRangeGenerator equivalent.

One anchor per BEV cell (Y, X) and rotation: centres at the voxel (x, y) centres (bin midpoints of
point_cloud_range with n_voxels, the same grid as voxel.py), size cfg.anchor_size, z = anchor_bottom_z
+ h/2 (our boxes carry the centre z). Layout is ours, (x, y, z, l, w, h, yaw) with l along the heading:
the official anchors (x_size=3.9, y_size=1.6) at yaw 0 / 1.57 are the same boxes (docs/model.md#calibration-and-labels).

Flat order: ((iy * X) + ix) * A + a, which is the order of the head outputs permuted to (B, Y, X, A).
Paper: 288 * 248 * 2 = 142,848 anchors.
"""
from __future__ import annotations

import torch
from torch import Tensor

from emiff_core.model.config import ModelConfig
from emiff_core.model.voxel import bin_midpoints


def num_anchors_per_cell(cfg: ModelConfig) -> int:
    return len(cfg.anchor_rotations)


def make_anchors(cfg: ModelConfig, device: torch.device | str | None = None,
                 dtype: torch.dtype = torch.float32) -> Tensor:
    """All anchors, (Y * X * A, 7) in vehicle_lidar, our box layout (centre z)."""
    x0, y0, _, x1, y1, _ = cfg.point_cloud_range
    X, Y, _ = cfg.n_voxels
    A = num_anchors_per_cell(cfg)
    l, w, h = cfg.anchor_size
    xs = bin_midpoints(x0, x1, X, device, dtype)
    ys = bin_midpoints(y0, y1, Y, device, dtype)
    rot = torch.tensor(cfg.anchor_rotations, device=device, dtype=dtype)
    yy, xx, rr = torch.meshgrid(ys, xs, rot, indexing="ij")          # each (Y, X, A)
    const = lambda v: torch.full_like(xx, v)                          # noqa: E731
    anchors = torch.stack([xx, yy, const(cfg.anchor_bottom_z + h / 2), const(l), const(w), const(h), rr], dim=-1)
    return anchors.reshape(Y * X * A, 7)
