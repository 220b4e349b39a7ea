"""CCM: camera-aware channel masking (docs/model.md#ccm, `CCMNet(C, mid, C, reduction=1)`).

One module, shared by both cameras: the per-side features are stacked in camera order (veh, inf) to
(n*B, C, H, W) and each camera's 16-vector (intrinsics after resize, then the 12 values of [R|t] of
vehicle_lidar -> camera) is normalised by BatchNorm1d(16) over all n*B vectors, mapped by an MLP and
an SE layer to a channel mask M, which gates a Conv3x3+BN+ReLU feature branch; a 1x1 conv follows.
No residual. 54,816 parameters at C = mid = 64 (docs/model.md#parameter-counts).

Intrinsic quirk (docs/model.md#ccm): the official vector is [K00, K11, K02, K12] of ida @ K4 with K4's 4th column
zero, so a flipped frame gets fx' = -sw*fx and cx' = -sw*cx (not W - cx). Replicated exactly.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .views import ViewBatch


def camera_vector(view: ViewBatch) -> Tensor:
    """(B, 16): [sw*fx*s, sh*fy, sw*cx*s, sh*cy, E[0, :], E[1, :], E[2, :]] with s = -1 on flipped frames."""
    K, E = view.K, view.E                                         # (B, 3, 3), (B, 4, 4)
    sw, sh = view.scale[:, 0], view.scale[:, 1]                   # (B,)
    sign = 1.0 - 2.0 * view.flip.to(K.dtype)                      # (B,) -1 where flipped
    intr = torch.stack((sign * sw * K[:, 0, 0], sh * K[:, 1, 1], sign * sw * K[:, 0, 2], sh * K[:, 1, 2]), dim=1)
    return torch.cat((intr, E[:, :3, :].reshape(-1, 12).to(K.dtype)), dim=1)


class CCM(nn.Module):
    """forward(feats: n x Tensor[B, C, H, W], views: n x ViewBatch) -> n x Tensor[B, C_out, H, W]."""

    def __init__(self, channels: int, mid_channels: int, out_channels: int | None = None, reduction: int = 1):
        super().__init__()
        out_channels = channels if out_channels is None else out_channels
        self.bn_cam = nn.BatchNorm1d(16)
        self.mlp = nn.Sequential(nn.Linear(16, mid_channels), nn.ReLU(inplace=True), nn.Dropout(0.0),
                                 nn.Linear(mid_channels, mid_channels), nn.Dropout(0.0))
        self.se = nn.Sequential(nn.Linear(mid_channels, mid_channels // reduction), nn.ReLU(inplace=True),
                                nn.Linear(mid_channels // reduction, mid_channels), nn.Sigmoid())
        self.feat = nn.Sequential(nn.Conv2d(channels, mid_channels, 3, 1, 1), nn.BatchNorm2d(mid_channels),
                                  nn.ReLU(inplace=True))
        self.out = nn.Conv2d(mid_channels, out_channels, 1)

    def forward(self, feats: list[Tensor], views: list[ViewBatch]) -> list[Tensor]:
        if len(feats) != len(views):
            raise ValueError(f"CCM: {len(feats)} feature maps but {len(views)} views")
        n = len(feats)
        B, C, H, W = feats[0].shape
        x = torch.stack(feats, dim=1).reshape(B * n, C, H, W)                       # (B*n, C, H, W), veh, inf per frame
        v = torch.stack([camera_vector(vb).to(x.dtype) for vb in views], dim=1)    # (B, n, 16)
        v = v.reshape(B * n, 16)
        if self.training and B * n == 1:
            # one camera vector (a vehicle-only frame at batch 1) has no batch statistics: use the running ones
            bn = self.bn_cam
            v = F.batch_norm(v, bn.running_mean, bn.running_var, bn.weight, bn.bias, False, 0.0, bn.eps)
        else:
            v = self.bn_cam(v)
        m = self.se(self.mlp(v))                                                    # (B*n, mid)
        y = self.out(self.feat(x) * m[:, :, None, None])                           # (B*n, C_out, H, W)
        return list(y.view(B, n, -1, H, W).unbind(dim=1))
