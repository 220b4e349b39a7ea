"""The 3D neck with its thin-z convs folded into 2D convs: the same sums, a faster kernel (fast path only).

Once z is small (lite: 4 -> 2 -> 1; paper: 12 -> 6 -> 3 -> 1), a Conv3d spends its time on the z padding and
on oneDNN's 3D kernels. A conv3d over a volume with Z_in z-slices is exactly a conv2d over the volume with
z folded into the channels: channel z*C + c of the folded map is channel c of slice z, and the folded
weight's block (z_out, z_in) is the 3D kernel's z-tap t = z_in - z_out*stride + pad (zero where no tap
reaches). Only the order of the additions changes (outputs within ~1e-5 of the 3D conv).

The z-major channel order makes folding free: a (B, C, X, Y, Z) tensor in channels_last_3d is laid out
(B, X, Y, Z, C), which is the folded (B, Z*C, X, Y) map in channels_last without a copy.

Which convs fold (measured on this project's 2-core CPU, `bench/bench_model.py --fast`, docs/realtime.md):
every conv whose input has Z <= 3, and stride-2 convs over Z <= 4. At lite that is all but the first residual
block (z = 4); at paper the z = 3 block and the last conv. Convs that stay 3D run in channels_last_3d up to
128 output channels and in the default layout above (oneDNN's channels_last_3d Conv3d was 1.7-2x slower at
256 channels on a 248x288 grid).
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from .neck3d import ImVoxelNeck, ResModule3d


def should_fold(conv: nn.Conv3d, z_in: int) -> bool:
    return z_in <= 3 or (conv.stride[2] > 1 and z_in <= 4)


def z_out(conv: nn.Conv3d, z_in: int) -> int:
    return (z_in + 2 * conv.padding[2] - conv.dilation[2] * (conv.kernel_size[2] - 1) - 1) // conv.stride[2] + 1


def fold_conv3d(conv: nn.Conv3d, z_in: int) -> nn.Conv2d:
    """conv (Conv3d over (B, Ci, X, Y, z_in), stride 1 in x and y) -> the Conv2d over (B, z_in*Ci, X, Y)
    (channel z*Ci + c) giving (B, z_out*Co, X, Y) (channel z*Co + c)."""
    if conv.groups != 1 or conv.stride[:2] != (1, 1) or conv.dilation != (1, 1, 1):
        raise ValueError(f"fold_conv3d: only plain convs with x/y stride 1 fold, got {conv}")
    w = conv.weight.detach()                                    # (Co, Ci, kx, ky, kz)
    Co, Ci, kx, ky, kz = w.shape
    Zo = z_out(conv, z_in)
    folded = nn.Conv2d(Ci * z_in, Co * Zo, (kx, ky), padding=conv.padding[:2], bias=conv.bias is not None)
    W = torch.zeros(Co * Zo, Ci * z_in, kx, ky, dtype=w.dtype, device=w.device)
    for zo in range(Zo):
        for t in range(kz):
            zi = zo * conv.stride[2] - conv.padding[2] + t
            if 0 <= zi < z_in:
                W[zo * Co:(zo + 1) * Co, zi * Ci:(zi + 1) * Ci] = w[..., t]
    with torch.no_grad():
        folded.weight.copy_(W)
        if conv.bias is not None:
            folded.bias.copy_(conv.bias.detach().repeat(Zo))
    return folded


class _Res2d(nn.Module):
    """ResModule3d with both convs folded: relu(conv1(relu(conv0(x))) + x) on (B, Z*C, X, Y)."""

    def __init__(self, conv0: nn.Conv2d, conv1: nn.Conv2d):
        super().__init__()
        self.conv0, self.conv1 = conv0, conv1

    def forward(self, x: Tensor) -> Tensor:
        return torch.relu(self.conv1(torch.relu(self.conv0(x))) + x)


class _Layout3d(nn.Module):
    """A 3D stage run with its input in `fmt` (channels_last_3d or contiguous)."""

    def __init__(self, module: nn.Module, fmt: torch.memory_format):
        super().__init__()
        self.module, self.fmt = module, fmt
        for m in module.modules():
            if isinstance(m, nn.Conv3d):
                m.weight.data = m.weight.data.contiguous(memory_format=fmt)

    def forward(self, x: Tensor) -> Tensor:
        return self.module(x.contiguous(memory_format=self.fmt))


def _convs(stage: nn.Module) -> list[nn.Conv3d]:
    return [m for m in stage.modules() if isinstance(m, nn.Conv3d)]


class FoldedNeck(nn.Module):
    """forward(x: Tensor[B, C_in, X, Y, Z]) -> Tensor[B, out, Y, X], as ImVoxelNeck, from a BN-folded copy.

    neck's stages (residual blocks and conv+ReLU) run in order; from the first stage whose convs fold, the
    volume is folded once and the rest are 2D."""

    def __init__(self, neck: ImVoxelNeck, channels_last: bool = True):
        super().__init__()
        if any(isinstance(m, nn.BatchNorm3d) for m in neck.modules()):
            raise ValueError("FoldedNeck: fold the BatchNorms into the convs first (accelerate.fold_bn)")
        self.n_z = neck.n_z
        stages3d, stages2d = [], []
        z = neck.n_z
        for stage in neck.model:
            convs = _convs(stage)
            if stages2d or all(should_fold(c, z) for c in convs):
                if isinstance(stage, ResModule3d):
                    stages2d.append(_Res2d(fold_conv3d(convs[0], z), fold_conv3d(convs[1], z)))
                else:   # Sequential(conv, Identity (the folded BN)[, ReLU])
                    relu = any(isinstance(m, nn.ReLU) for m in stage)
                    conv2d = fold_conv3d(convs[0], z)
                    stages2d.append(nn.Sequential(conv2d, nn.ReLU()) if relu else conv2d)
            else:
                big = max(c.out_channels for c in convs) > 128
                fmt = torch.contiguous_format if (big or not channels_last) else torch.channels_last_3d
                stages3d.append(_Layout3d(stage, fmt))
            z = z_out(convs[-1], z) if not isinstance(stage, ResModule3d) else z
        if z != 1:
            raise ValueError(f"FoldedNeck: the neck ends at z = {z}, expected 1")
        self.stages3d, self.stages2d = nn.Sequential(*stages3d), nn.Sequential(*stages2d)
        if channels_last:
            for m in self.stages2d.modules():
                if isinstance(m, nn.Conv2d):
                    m.weight.data = m.weight.data.contiguous(memory_format=torch.channels_last)
        self.channels_last = channels_last

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 5 or x.shape[-1] != self.n_z:
            raise ValueError(f"FoldedNeck: expected (B, C, X, Y, {self.n_z}), got {tuple(x.shape)}")
        x = self.stages3d(x)                                           # (B, C', X, Y, Z')
        if len(self.stages2d):
            B, C, X, Y, Z = x.shape
            x = x.contiguous(memory_format=torch.channels_last_3d)    # laid out (B, X, Y, Z, C)
            x = x.permute(0, 4, 1, 2, 3).reshape(B, Z * C, X, Y)       # (B, Z*C, X, Y), channels_last, no copy
            if not self.channels_last:
                x = x.contiguous()
            x = self.stages2d(x)                                       # (B, out, X, Y): z is 1 now
            return x.transpose(-1, -2)                                 # (B, out, Y, X)
        return x[..., 0].transpose(-1, -2)
