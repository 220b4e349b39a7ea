"""Multi-scale regeneration on the receiver side (docs/model.md#fc-feature-compressor, `MultiScaleBlock`).

The infrastructure sends one stride-4 map; the vehicle rebuilds a 4-level pyramid from the decoded
f^S': x0 = [Conv3x3+BN+ReLU] x 2, and x_{l+1} = [Conv3x3 s2+BN+ReLU, Conv3x3+BN+ReLU](x_l), each level
with its own weights (convs with bias, default BN). 296,448 parameters at C=64 (docs/model.md#parameter-counts).
"""
from __future__ import annotations

from torch import Tensor, nn


def _double(c: int, first_stride: int) -> nn.Sequential:
    return nn.Sequential(nn.Conv2d(c, c, 3, first_stride, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True),
                         nn.Conv2d(c, c, 3, 1, 1), nn.BatchNorm2d(c), nn.ReLU(inplace=True))


class MultiScaleBlock(nn.Module):
    """forward(x (Tensor[B, C, H4, W4])) -> 4 maps (Tensor[B, C, H4/2^l, W4/2^l]), l = 0..3."""

    def __init__(self, channels: int, levels: int = 4):
        super().__init__()
        self.blocks = nn.ModuleList(_double(channels, 1 if i == 0 else 2) for i in range(levels))

    def forward(self, x: Tensor) -> list[Tensor]:
        outs = []
        for block in self.blocks:
            x = block(x)          # (B, C, H4/2^l, W4/2^l)
            outs.append(x)
        return outs
