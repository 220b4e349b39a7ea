"""What crossing the link does to f_T, in torch, for training (docs/architecture.md#the-feature-frame).

The torch twin of msg_codec/quantize.py (which this package may not import): the same float32 operations in the
same order, so `simulate_wire` equals msg_codec's encode + decode bit for bit (tests/codec/test_quantize.py).

  fp32         identity (the paper's setting)
  fp16         round to nearest even: |x - y| <= 2^-11 |x| for normal values, <= 2^-25 below 2^-14;
               values beyond 65504 raise ValueError (the encoder refuses them)
  int8         symmetric, scale = max|x| / 127, y = clip(round_half_even(x / scale), -127, 127) * scale:
               |x - y| <= scale / 2 (+ float32 rounding, < scale * 2^-16)
    per-tensor   one scale per sample (the wire carries one sample per message)
    per-channel  one scale per (sample, channel)

The backward pass is straight-through: d y / d x = 1, so training sees the rounding but not a zero gradient.
"""
from __future__ import annotations

import torch
from torch import Tensor

DTYPES = ("fp32", "fp16", "int8")
QUANTS = ("none", "per-tensor", "per-channel")
INT8_QMAX = 127


def _check(x: Tensor, dtype: str, quant: str) -> None:
    if dtype not in DTYPES or quant not in QUANTS or (dtype == "int8") == (quant == "none"):
        raise ValueError(f"wire ({dtype!r}, {quant!r}): expected ('fp32'|'fp16', 'none') or "
                         f"('int8', 'per-tensor'|'per-channel')")
    if x.ndim != 4 or x.dtype != torch.float32:
        raise ValueError(f"simulate_wire input {tuple(x.shape)} {x.dtype}: expected float32 (B, C, H, W)")


def _int8(x: Tensor, quant: str) -> Tensor:
    B, C, H, W = x.shape
    a = x.abs()
    if quant == "per-tensor":
        amax = a.reshape(B, -1).amax(dim=1).reshape(B, 1, 1, 1)      # (B, 1, 1, 1)
    else:
        amax = a.reshape(B, C, -1).amax(dim=2).reshape(B, C, 1, 1)   # (B, C, 1, 1)
    scale = amax / INT8_QMAX                                          # float32 division, as numpy
    safe = torch.where(scale > 0, scale, torch.ones_like(scale))      # zero channel: x is all 0 there
    q = torch.clamp(torch.round(x / safe), -INT8_QMAX, INT8_QMAX)     # torch.round: half to even
    q = q.to(torch.int8).float()                                      # as on the wire: int8 has no -0
    return q * scale


class _StraightThrough(torch.autograd.Function):
    """Forward: the wire's values y exactly (x + (y - x).detach() would flip signed zeros); backward: identity."""

    @staticmethod
    def forward(ctx, x: Tensor, y: Tensor) -> Tensor:
        return y

    @staticmethod
    def backward(ctx, grad: Tensor):
        return grad, None


def simulate_wire(x: Tensor, dtype: str = "fp32", quant: str = "none") -> Tensor:
    """x (Tensor[B, C, H, W] float32) -> what the vehicle decodes, same shape; straight-through gradient.

    dtype / quant take the plain strings (msg_codec.quantize.WireDtype / QuantMode values work too).
    """
    dtype, quant = str(getattr(dtype, "value", dtype)), str(getattr(quant, "value", quant))
    _check(x, dtype, quant)
    if dtype == "fp32":
        return x
    with torch.no_grad():
        y = x.half().float() if dtype == "fp16" else _int8(x, quant)
        if dtype == "fp16" and not torch.isfinite(y).all():
            # the encoder refuses such a frame (msg_codec.quantize.to_fp16): fail here too, not train on Inf
            raise ValueError(f"fp16 cannot hold max|x| = {x.abs().max().item()!r} (fp16 max 65504)")
    return _StraightThrough.apply(x, y)
