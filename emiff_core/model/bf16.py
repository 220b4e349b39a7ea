"""Optional bf16 inference of the conv-heavy modules (backbone, FPN, 3D neck), NOT exact (AP changes:
docs/realtime.md). Everything else, and all geometry, stays float32.

A module in bf16 keeps bf16 weights and casts its float inputs to bf16 and its outputs back to float32
(explicit casts rather than autocast, so that the fast path can still trace it).

oneDNN's bf16 Conv3d is wrong on this project's CPU (relative error 1.27 or inf, measured with torch
2.13 on a Sapphire-Rapids-class CPU with AMX) when the input's last dimension is at most 2 and the
conv strides that dimension by 2: exactly the 3D neck's second z-stride conv at the lite preset
(z 4 -> 2 -> 1). `GuardedConv3d` runs that case in float32.
"""
from __future__ import annotations

import copy

import torch
from torch import Tensor, nn

BF16_MODULES = ("backbone", "neck", "neck3d", "neck3d_i")


def bf16_conv3d_is_wrong(conv: nn.Conv3d, x_shape) -> bool:
    """The oneDNN bf16 Conv3d failure case: last dim <= 2 and stride > 1 along it."""
    return x_shape[-1] <= 2 and conv.stride[-1] > 1


class GuardedConv3d(nn.Module):
    """A Conv3d in bf16, except in the failure case, where its float32 copy runs (output cast to x's dtype)."""

    def __init__(self, conv: nn.Conv3d):
        super().__init__()
        self.fp32 = conv.float()
        self.bf16 = copy.deepcopy(conv).bfloat16()

    def forward(self, x: Tensor) -> Tensor:
        if bf16_conv3d_is_wrong(self.fp32, x.shape):
            return self.fp32(x.float()).to(x.dtype)
        return self.bf16(x.to(torch.bfloat16))


def _cast(x, dtype):
    if isinstance(x, Tensor) and x.is_floating_point():
        return x.to(dtype)
    if isinstance(x, (list, tuple)):
        return type(x)(_cast(t, dtype) for t in x)
    return x


class Bf16(nn.Module):
    """module in bf16: float inputs cast to bf16, outputs back to float32."""

    def __init__(self, module: nn.Module):
        super().__init__()
        for child in list(module.modules()):
            for cname, c in list(child.named_children()):
                if isinstance(c, nn.Conv3d):
                    setattr(child, cname, GuardedConv3d(c))
        guarded = [m for m in module.modules() if isinstance(m, GuardedConv3d)]
        module.bfloat16()                        # every weight, also the guards' fp32 copies: put those back
        for g in guarded:
            g.fp32.float()
        self.module = module

    def forward(self, *args, **kwargs):
        return _cast(self.module(*_cast(args, torch.bfloat16), **kwargs), torch.float32)


def use_bf16(half: nn.Module) -> None:
    """In place: the conv-heavy children of an InfraHalf or VehicleHalf in bf16."""
    for name in BF16_MODULES:
        child = getattr(half, name, None)
        if child is not None:
            setattr(half, name, Bf16(child))
