"""MCA = MFC + MFS (docs/model.md#mca-mfc-and-mfs).

* MFC (`DCN_Up_Conv_List`), one instance per side with its own weights: for scale l = 0..3 a DCNv1 block
  (dcn.py) at the level's resolution, then `UpConv(l)`: one double_conv for l = 0, else l x [bilinear
  x2 upsample (align_corners=True), double_conv]. Every output is at stride 4: (B, C, H/4, W/4).
  708,296 parameters at C=64 (docs/model.md#parameter-counts).
* MFS: scale attention without learned projections: q = GAP(f_veh), k_m = GAP(f^m),
  w = softmax_m(q . k_m / sqrt(C)), f_inf = sum_m w_m f^m (the raw features are the values).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn

from .dcn import DeformConvBlock


def double_conv(c: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c, c, 3, 1, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                         nn.Conv2d(c, c, 3, 1, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True))


class Upsample2x(nn.Module):
    """Bilinear x2 with align_corners=True (docs/model.md#mca-mfc-and-mfs); a module so the summary lists it."""

    def forward(self, x: Tensor) -> Tensor:
        return F.interpolate(x, scale_factor=2, mode="bilinear", align_corners=True)


class UpConv(nn.Module):
    """forward(x (Tensor[B, C, h, w])) -> Tensor[B, C, h*2^l, w*2^l]."""

    def __init__(self, channels: int, level: int):
        super().__init__()
        if level == 0:
            self.body = double_conv(channels)
        else:
            self.body = nn.Sequential(*[m for _ in range(level) for m in (Upsample2x(), double_conv(channels))])

    def forward(self, x: Tensor) -> Tensor:
        return self.body(x)


class MFC(nn.Module):
    """forward(feats: 4 x Tensor[B, C, H4/2^l, W4/2^l]) -> 4 x Tensor[B, C, H4, W4]."""

    def __init__(self, channels: int, levels: int = 4):
        super().__init__()
        self.dcn = nn.ModuleList(DeformConvBlock(channels) for _ in range(levels))
        self.upconv = nn.ModuleList(UpConv(channels, l) for l in range(levels))

    def forward(self, feats: list[Tensor]) -> list[Tensor]:
        if len(feats) != len(self.dcn):
            raise ValueError(f"MFC: expected {len(self.dcn)} scales, got {len(feats)}")
        outs = [up(dcn(f)) for dcn, up, f in zip(self.dcn, self.upconv, feats)]
        size = outs[0].shape[2:]
        if any(o.shape[2:] != size for o in outs):
            raise ValueError(f"MFC: upsampled scales {[tuple(o.shape[2:]) for o in outs]} differ; the padded "
                             "image size must be a multiple of 32 (pad_divisor, docs/model.md#input-and-schedule)")
        return outs


def mfs(f_veh: Tensor, feats: list[Tensor]) -> Tensor:
    """Scale attention (docs/model.md#mca-mfc-and-mfs). f_veh (Tensor[B, C, H, W]), feats 4 x Tensor[B, C, H, W] -> Tensor[B, C, H, W]."""
    B, C = f_veh.shape[:2]
    stack = torch.stack(feats, dim=1)                                   # (B, M, C, H, W)
    q = f_veh.mean(dim=(2, 3))                                          # (B, C)
    k = stack.mean(dim=(3, 4))                                          # (B, M, C)
    w = torch.softmax((k @ q[:, :, None]).squeeze(-1) / math.sqrt(C), dim=1)   # (B, M)
    return (w[:, :, None, None, None] * stack).sum(dim=1)               # (B, C, H, W)
