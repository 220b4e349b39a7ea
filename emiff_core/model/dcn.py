"""DCNv1 in pure PyTorch (docs/model.md#mca-mfc-and-mfs: mmcv `DeformConv2dPack`, deform_groups 1, no bias).

The maths is `deform_conv2d`: for every output pixel and kernel tap k = (i, j) the input is sampled
bilinearly at p = p0 + (i, j) * dilation + offset_k, where the offset channels are interleaved
(dy_k, dx_k) per tap, as in mmcv and torchvision. Out-of-image corners contribute zero, which is what
`grid_sample(padding_mode='zeros', align_corners=False)` does when pixel coordinates are mapped with
g = (2p + 1) / size - 1. The sampled columns are then contracted with the weight. Gradients to the
input, the offsets and the weight come from autograd (grid_sample differentiates its grid).

`DeformConv2d` is the thin module: its offsets come from an internal Conv2d(C_in -> 2*k*k, same
stride/padding, with bias) that is zero-initialised, so training starts from a plain conv (docs/model.md#mca-mfc-and-mfs).
"""
from __future__ import annotations

import math

import torch
import torch.nn.functional as F
from torch import Tensor, nn


def deform_conv2d(x: Tensor, offset: Tensor, weight: Tensor, stride: int = 1, padding: int = 1,
                  dilation: int = 1) -> Tensor:
    """x (Tensor[B, C, H, W]), offset (Tensor[B, 2*kh*kw, Ho, Wo]), weight (Tensor[Co, C, kh, kw])
    -> Tensor[B, Co, Ho, Wo]. DCNv1: no modulation mask, no bias."""
    B, C, H, W = x.shape
    Co, Ci, kh, kw = weight.shape
    K = kh * kw
    Ho = (H + 2 * padding - dilation * (kh - 1) - 1) // stride + 1
    Wo = (W + 2 * padding - dilation * (kw - 1) - 1) // stride + 1
    if Ci != C or tuple(offset.shape) != (B, 2 * K, Ho, Wo):
        raise ValueError(f"deform_conv2d: x {tuple(x.shape)}, weight {tuple(weight.shape)} need offset "
                         f"{(B, 2 * K, Ho, Wo)}, got {tuple(offset.shape)}")
    dev, dt = x.device, x.dtype
    ti = torch.arange(kh, device=dev, dtype=dt).repeat_interleave(kw) * dilation      # (K,) tap rows
    tj = torch.arange(kw, device=dev, dtype=dt).repeat(kh) * dilation                 # (K,) tap cols
    oy = torch.arange(Ho, device=dev, dtype=dt) * stride - padding                    # (Ho,)
    ox = torch.arange(Wo, device=dev, dtype=dt) * stride - padding                    # (Wo,)
    off = offset.view(B, K, 2, Ho, Wo)
    py = (ti[:, None, None] + oy[None, :, None]) + off[:, :, 0]                       # (B, K, Ho, Wo)
    px = (tj[:, None, None] + ox[None, None, :]) + off[:, :, 1]                       # (B, K, Ho, Wo)
    grid = torch.stack(((2 * px + 1) / W - 1, (2 * py + 1) / H - 1), dim=-1)          # (B, K, Ho, Wo, 2)
    cols = F.grid_sample(x, grid.view(B, K * Ho, Wo, 2), mode="bilinear", padding_mode="zeros",
                         align_corners=False)                                         # (B, C, K*Ho, Wo)
    cols = cols.view(B, C * K, Ho * Wo)                                               # (B, C*K, Ho*Wo)
    out = torch.matmul(weight.reshape(Co, C * K), cols)                               # (B, Co, Ho*Wo)
    return out.view(B, Co, Ho, Wo)


class DeformConv2d(nn.Module):
    """forward(x (Tensor[B, C_in, H, W])) -> Tensor[B, C_out, Ho, Wo]; offsets predicted from x."""

    def __init__(self, c_in: int, c_out: int, kernel_size: int = 3, stride: int = 1, padding: int = 1,
                 dilation: int = 1):
        super().__init__()
        self.stride, self.padding, self.dilation = stride, padding, dilation
        self.weight = nn.Parameter(torch.empty(c_out, c_in, kernel_size, kernel_size))
        # mmcv DeformConv2d init: uniform(-1/sqrt(n), 1/sqrt(n)), n = c_in * k * k
        bound = 1.0 / math.sqrt(c_in * kernel_size * kernel_size)
        nn.init.uniform_(self.weight, -bound, bound)
        self.conv_offset = nn.Conv2d(c_in, 2 * kernel_size * kernel_size, kernel_size, stride, padding, dilation)
        nn.init.zeros_(self.conv_offset.weight)    # docs/model.md#mca-mfc-and-mfs: zero-initialised offsets
        nn.init.zeros_(self.conv_offset.bias)

    def forward(self, x: Tensor) -> Tensor:
        offset = self.conv_offset(x)               # (B, 2*k*k, Ho, Wo), (dy, dx) per tap
        return deform_conv2d(x, offset, self.weight, self.stride, self.padding, self.dilation)


class DeformConvBlock(nn.Module):
    """`DeformConv` of docs/model.md#mca-mfc-and-mfs: DeformConv2d(C, C, 3, no bias) -> BN(C, momentum 0.1) -> ReLU."""

    def __init__(self, channels: int):
        super().__init__()
        self.dcn = DeformConv2d(channels, channels)
        self.bn = nn.BatchNorm2d(channels, momentum=0.1)
        self.relu = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.relu(self.bn(self.dcn(x)))


@torch.no_grad()
def offset_magnitudes(model: nn.Module, run) -> dict[str, tuple[float, float, tuple[int, int]]]:
    """Run `run()` (one or more forwards of `model`) and return, per DeformConv2d by module name,
    (mean |offset| px, max |offset| px, (h, w) of its input map) over every call."""
    sums: dict[str, list] = {}

    def hook(name):
        def f(mod, inp, out):                      # out: (B, 2*k*k, Ho, Wo) offsets from the offset conv
            s = sums.setdefault(name, [0.0, 0, 0.0, tuple(inp[0].shape[2:])])
            a = out.abs()
            s[0] += float(a.sum())
            s[1] += a.numel()
            s[2] = max(s[2], float(a.max()))
        return f

    handles = [m.conv_offset.register_forward_hook(hook(n)) for n, m in model.named_modules()
               if isinstance(m, DeformConv2d)]
    try:
        run()
    finally:
        for h in handles:
            h.remove()
    return {n: (s[0] / max(s[1], 1), s[2], s[3]) for n, s in sums.items()}
