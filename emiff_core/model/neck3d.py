"""3D neck: OutdoorImVoxelNeck (docs/model.md#3d-neck-head-and-losses), fused volume -> BEV map.

Res(C) -> Conv(C -> out/2, stride (1,1,2)) -> Res(out/2) -> Conv(out/2 -> out, stride (1,1,2)) -> Res(out)
-> Conv(out -> out, kernel (3,3,kz), pad (1,1,0)), every conv without bias, followed by BN3d + ReLU.
The paper (C=64, out=256, Z=12) gives 64 -> 128 -> 256 channels and z 12 -> 6 -> 3 -> 1 with kz=3.
Here kz is whatever z is left after the two stride-2 convs, so z reaches 1 for any n_voxels[2].
"""
from __future__ import annotations

from torch import Tensor, nn


def _conv_bn_relu(c_in: int, c_out: int, kernel=3, stride=1, padding=1, relu: bool = True) -> nn.Sequential:
    layers = [nn.Conv3d(c_in, c_out, kernel, stride=stride, padding=padding, bias=False), nn.BatchNorm3d(c_out)]
    if relu:
        layers.append(nn.ReLU(inplace=True))
    return nn.Sequential(*layers)


class ResModule3d(nn.Module):
    """conv3x3x3+BN+ReLU, conv3x3x3+BN, + identity, ReLU (mmdet3d ResModule)."""

    def __init__(self, channels: int):
        super().__init__()
        self.conv0 = _conv_bn_relu(channels, channels)
        self.conv1 = _conv_bn_relu(channels, channels, relu=False)
        self.act = nn.ReLU(inplace=True)

    def forward(self, x: Tensor) -> Tensor:
        return self.act(self.conv1(self.conv0(x)) + x)


def z_after_stride2(n_z: int) -> int:
    """z size after two k3 / stride 2 / pad 1 convs: 12 -> 6 -> 3, 4 -> 2 -> 1."""
    for _ in range(2):
        n_z = (n_z - 1) // 2 + 1
    return n_z


class ImVoxelNeck(nn.Module):
    """forward(x: Tensor[B, C_in, X, Y, Z]) -> Tensor[B, out_channels, Y, X] (BEV)."""

    def __init__(self, in_channels: int, out_channels: int, n_z: int):
        super().__init__()
        if out_channels % 2 or n_z < 1:
            raise ValueError(f"ImVoxelNeck: out_channels {out_channels} must be even and n_z {n_z} >= 1")
        mid = out_channels // 2
        kz = z_after_stride2(n_z)
        self.n_z = n_z
        self.model = nn.Sequential(
            ResModule3d(in_channels),
            _conv_bn_relu(in_channels, mid, stride=(1, 1, 2)),
            ResModule3d(mid),
            _conv_bn_relu(mid, out_channels, stride=(1, 1, 2)),
            ResModule3d(out_channels),
            _conv_bn_relu(out_channels, out_channels, kernel=(3, 3, kz), padding=(1, 1, 0)),
        )
        self.reset_parameters()

    def reset_parameters(self) -> None:
        # mmcv ConvModule's own init: Kaiming normal (fan_out, relu) on convs, BN weight 1 / bias 0
        for m in self.modules():
            if isinstance(m, nn.Conv3d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")
            elif isinstance(m, nn.BatchNorm3d):
                nn.init.ones_(m.weight)
                nn.init.zeros_(m.bias)

    def forward(self, x: Tensor) -> Tensor:
        if x.dim() != 5 or x.shape[-1] != self.n_z:
            raise ValueError(f"ImVoxelNeck: expected (B, C, X, Y, {self.n_z}), got {tuple(x.shape)}")
        x = self.model(x)                       # (B, out, X, Y, 1)
        return x[..., 0].transpose(-1, -2)      # (B, out, Y, X), as x[..., 0].transpose(-1, -2) in the code
