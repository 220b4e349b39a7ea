"""FC: the feature compressor (docs/model.md#fc-feature-compressor, `NaiveCompressor_UNet`).

Split into the two halves that run on different machines:
* `FCEncoder` (infrastructure node): channel compressor CC = Conv3x3(C->c)+BN(eps 1e-3, mom 0.01)+ReLU,
  then alpha = log4(SCR) spatial compressor layers SC = Conv3x3 s2 (c->c)+BN+ReLU. Its output is the
  transmitted tensor f^T (B, c, H/4/2^alpha, W/4/2^alpha); c = C / CCR.
* `FCDecoder` (vehicle node): alpha x ConvTranspose2d(c, c, 4, 2, 1, no bias) (SD), then the channel
  decompressor CD = [Conv3x3+BN(eps 1e-3, mom 0.01)+ReLU] x 2 back to C channels: f^S' (B, C, H/4, W/4).
Together: 38,431 parameters at C=64, CCR 64, SCR 4 (docs/model.md#parameter-counts).
"""
from __future__ import annotations

from torch import Tensor, nn


def _cbr(c_in: int, c_out: int, stride: int = 1, eps: float = 1e-5, momentum: float = 0.1) -> list[nn.Module]:
    return [nn.Conv2d(c_in, c_out, 3, stride, 1), nn.BatchNorm2d(c_out, eps=eps, momentum=momentum),
            nn.ReLU(inplace=True)]


class FCEncoder(nn.Module):
    """forward(p2 (Tensor[B, C, H4, W4])) -> f_T (Tensor[B, c, H4/2^alpha, W4/2^alpha])."""

    def __init__(self, channels: int, fc_channels: int, fc_layers: int):
        super().__init__()
        self.channel = nn.Sequential(*_cbr(channels, fc_channels, eps=1e-3, momentum=0.01))
        self.spatial = nn.Sequential(*[m for _ in range(fc_layers) for m in _cbr(fc_channels, fc_channels, stride=2)])

    def forward(self, x: Tensor) -> Tensor:
        return self.spatial(self.channel(x))


class FCDecoder(nn.Module):
    """forward(f_T (Tensor[B, c, h, w])) -> f^S' (Tensor[B, C, h*2^alpha, w*2^alpha])."""

    def __init__(self, channels: int, fc_channels: int, fc_layers: int):
        super().__init__()
        self.spatial = nn.Sequential(*[nn.ConvTranspose2d(fc_channels, fc_channels, 4, 2, 1, bias=False)
                                       for _ in range(fc_layers)])
        self.channel = nn.Sequential(*_cbr(fc_channels, channels, eps=1e-3, momentum=0.01),
                                     *_cbr(channels, channels, eps=1e-3, momentum=0.01))

    def forward(self, x: Tensor) -> Tensor:
        return self.channel(self.spatial(x))
