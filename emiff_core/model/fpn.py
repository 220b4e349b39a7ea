"""FPN neck (docs/model.md#backbones-and-fpn): mmdet FPN(in_channels, out C, num_outs 4, no extra convs).

1x1 lateral convs and 3x3 output convs, both with bias and without norm or activation; the top-down
path adds the nearest-upsampled coarser lateral (upsampled to the finer map's size, as mmdet does);
Xavier-uniform init, zero bias. Output strides 4/8/16/32.

The infrastructure side uses P2 only (docs/model.md#backbones-and-fpn); `p2_only=True` computes just that (the full top-down path but only
the first output conv). fpn_convs 1-3 still exist there, so the parameter count and the checkpoint
layout stay those of the official model (docs/model.md#parameter-counts).
"""
from __future__ import annotations

import torch.nn.functional as F
from torch import Tensor, nn


class FPN(nn.Module):
    """forward(feats: 4 x Tensor[B, c_l, H_l, W_l]) -> 4 x Tensor[B, C, H_l, W_l]."""

    def __init__(self, in_channels: tuple[int, ...], out_channels: int):
        super().__init__()
        self.lateral_convs = nn.ModuleList(nn.Conv2d(c, out_channels, 1) for c in in_channels)
        self.fpn_convs = nn.ModuleList(nn.Conv2d(out_channels, out_channels, 3, padding=1) for _ in in_channels)
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.xavier_uniform_(m.weight)
                nn.init.zeros_(m.bias)

    def _top_down(self, feats: list[Tensor]) -> list[Tensor]:
        if len(feats) != len(self.lateral_convs):
            raise ValueError(f"FPN: expected {len(self.lateral_convs)} input maps, got {len(feats)}")
        lat = [conv(f) for conv, f in zip(self.lateral_convs, feats)]   # each (B, C, H_l, W_l)
        for i in range(len(lat) - 1, 0, -1):
            lat[i - 1] = lat[i - 1] + F.interpolate(lat[i], size=lat[i - 1].shape[2:], mode="nearest")
        return lat

    def forward(self, feats: list[Tensor], p2_only: bool = False) -> list[Tensor] | Tensor:
        """All 4 outputs, or with p2_only just the stride-4 one (B, C, H/4, W/4): `neck_i(x)[0]`."""
        lat = self._top_down(feats)
        if p2_only:
            return self.fpn_convs[0](lat[0])
        return [conv(x) for conv, x in zip(self.fpn_convs, lat)]
