"""Quantization maths of the feature frame, numpy only (the torch twin is emiff_core/model/wire_sim.py).

Wire dtypes (docs/architecture.md#the-feature-frame): fp32 is the paper's setting; fp16 and int8 are options.

fp16: round to nearest even (IEEE cast). Error bound, for x in float32:
    normal range 2^-14 <= |x| <= 65504:   |x - deq| <= 2^-11 * |x|     (half of fp16's 10-bit mantissa ulp)
    subnormal range |x| < 2^-14:          |x - deq| <= 2^-25           (half of the subnormal spacing 2^-24)
  Values fp16 cannot hold (|x| rounds beyond 65504) are refused, never sent as Inf.

int8, symmetric, no zero point: scale = max|x| / 127 in float32, q = clip(round_half_even(x / scale), -127, 127),
deq = float32(q) * scale. `per-tensor` uses one scale; `per-channel` one scale per channel C (axis ndim-3, so
(C, H, W) and (1, C, H, W) both work). A channel of zeros gets scale 0 and decodes to exact zeros. Error bound:
    |x - deq| <= scale / 2, up to float32 rounding of the division and the product: < scale * (1/2 + 2^-16),
  per element with its own channel's scale (derivation: fl(x/s) and fl(q*s) each add at most 2^-24 relative,
  on values of at most 127 units, so 2 * 127 * 2^-24 < 2^-16 extra units).

Every operation is a single float32 IEEE operation in a fixed order, so wire_sim.py reproduces it bit for bit.
"""
from __future__ import annotations

from dataclasses import dataclass
from enum import Enum

import numpy as np

from msg_codec.errors import InvalidFrame, InvalidValue

FP16_MAX = 65504.0
INT8_QMAX = 127  # symmetric range [-127, 127]; -128 is never produced


class WireDtype(str, Enum):
    """Tensor dtype on the wire. A str enum: wire_sim.py (torch side) takes the same plain strings."""
    FP32 = "fp32"
    FP16 = "fp16"
    INT8 = "int8"


class QuantMode(str, Enum):
    """int8 quantization mode; NONE for the float dtypes."""
    NONE = "none"
    PER_TENSOR = "per-tensor"
    PER_CHANNEL = "per-channel"


def resolve_modes(dtype: str, quant: str | None) -> tuple[WireDtype, QuantMode]:
    """Parse and check a (dtype, quant) pair. quant=None means `none` for fp32/fp16 and `per-channel` for int8."""
    try:
        d = WireDtype(dtype)
    except ValueError:
        raise InvalidFrame(f"wire dtype {dtype!r}: expected one of {[m.value for m in WireDtype]}") from None
    if quant is None:
        q = QuantMode.PER_CHANNEL if d is WireDtype.INT8 else QuantMode.NONE
    else:
        try:
            q = QuantMode(quant)
        except ValueError:
            raise InvalidFrame(f"quant mode {quant!r}: expected one of {[m.value for m in QuantMode]}") from None
    if (d is WireDtype.INT8) == (q is QuantMode.NONE):
        raise InvalidFrame(f"quant {q.value!r} does not go with dtype {d.value!r}: int8 needs per-tensor or "
                           f"per-channel, fp32/fp16 need none")
    return d, q


def channel_axis(ndim: int) -> int:
    """Axis of C in (C, H, W) or (B, C, H, W)."""
    if ndim not in (3, 4):
        raise InvalidFrame(f"tensor ndim {ndim}: expected (C, H, W) or (B, C, H, W)")
    return ndim - 3



@dataclass(frozen=True)
class WireSetting:
    """How f_T crosses the link, parsed once (`parse`) and used everywhere: the infrastructure node's `wire`
    and `zstd` parameters, the encoder, training's simulated link (emiff_core/model/wire_sim.py), the AB
    count of offline inference. fp32 without zstd is the paper's setting."""
    dtype: WireDtype = WireDtype.FP32
    quant: QuantMode = QuantMode.NONE
    zstd: bool = False

    NAMES = ("fp32", "fp16", "int8-per-tensor", "int8-per-channel")

    @classmethod
    def parse(cls, name: "str | WireSetting | None", zstd: bool = False) -> "WireSetting":
        """'int8-per-channel' -> WireSetting(INT8, PER_CHANNEL); None -> fp32. InvalidValue for anything else."""
        if isinstance(name, WireSetting):
            return name
        if name is None:
            name = "fp32"
        if name not in cls.NAMES:
            raise InvalidValue(f"wire {name!r}: expected one of {', '.join(cls.NAMES)}")
        dtype, _, quant = name.partition("-")
        return cls(WireDtype(dtype), QuantMode(quant or "none"), bool(zstd))

    @property
    def name(self) -> str:
        """The parameter spelling: 'fp32', 'fp16', 'int8-per-tensor', 'int8-per-channel'."""
        return self.dtype.value if self.quant is QuantMode.NONE else f"{self.dtype.value}-{self.quant.value}"

    @property
    def format(self) -> str:
        """The CompressedImage `format` of frames sent this way, e.g. 'emiff/v1;int8-per-tensor+zstd'."""
        from msg_codec.feature_frame import frame_format   # feature_frame imports this module
        return frame_format(self.dtype, self.quant, self.zstd)

    @property
    def lossy(self) -> bool:
        """False for fp32: the vehicle decodes exactly what was sent."""
        return self.dtype is not WireDtype.FP32

    def tensor_bytes(self, shape: tuple[int, ...]) -> int:
        """Bytes of a (C, H, W) or (1, C, H, W) tensor on the link before zstd: values in the wire dtype plus one
        float32 int8 scale per tensor or per channel."""
        n = 1
        for d in shape:
            n *= int(d)
        n_scales = {QuantMode.NONE: 0, QuantMode.PER_TENSOR: 1, QuantMode.PER_CHANNEL: int(shape[-3])}[self.quant]
        return n * {WireDtype.FP32: 4, WireDtype.FP16: 2, WireDtype.INT8: 1}[self.dtype] + 4 * n_scales

# ---- fp16 ---------------------------------------------------------------------------------------------------------
def to_fp16(x: np.ndarray) -> np.ndarray:
    """float32 -> float16 (round to nearest even); refuses values beyond the fp16 range."""
    with np.errstate(over="ignore"):                                   # overflow is reported below, by value
        h = np.asarray(x, dtype=np.float32).astype(np.float16)
    if not np.isfinite(h).all():
        big = float(np.max(np.abs(x)))
        raise InvalidFrame(f"fp16 cannot hold max|x| = {big!r} (fp16 max {FP16_MAX}); use fp32 or int8")
    return h


def from_fp16(h: np.ndarray) -> np.ndarray:
    return np.asarray(h, dtype=np.float16).astype(np.float32)


# ---- int8 ---------------------------------------------------------------------------------------------------------
def int8_scales(x: np.ndarray, quant: QuantMode) -> np.ndarray:
    """(n,) float32 scales: n = 1 per-tensor, n = C per-channel. x is (C, H, W) or (1, C, H, W)."""
    x = np.asarray(x, dtype=np.float32)
    if quant is QuantMode.PER_TENSOR:
        amax = np.max(np.abs(x)).reshape(1)                              # (1,)
    elif quant is QuantMode.PER_CHANNEL:
        ax = channel_axis(x.ndim)
        other = tuple(i for i in range(x.ndim) if i != ax)
        amax = np.max(np.abs(x), axis=other)                             # (C,)
    else:
        raise InvalidFrame(f"int8 needs per-tensor or per-channel, got {quant!r}")
    return (amax / np.float32(INT8_QMAX)).astype(np.float32)


def _broadcast(scales: np.ndarray, ndim: int, quant: QuantMode) -> np.ndarray:
    """Scales shaped to broadcast against the tensor: (1,)*ndim per-tensor, C on the channel axis per-channel."""
    shape = [1] * ndim
    if quant is QuantMode.PER_CHANNEL:
        shape[channel_axis(ndim)] = -1
    return scales.reshape(shape)


def quantize_int8(x: np.ndarray, quant: QuantMode) -> tuple[np.ndarray, np.ndarray]:
    """x float32 -> (q int8 same shape, scales float32 (n,)). Non-finite input is the caller's to refuse."""
    x = np.asarray(x, dtype=np.float32)
    scales = int8_scales(x, quant)
    s = _broadcast(scales, x.ndim, quant)
    safe = np.where(s > 0, s, np.float32(1.0))                           # zero channel: x is all 0 there
    q = np.clip(np.rint(x / safe), -INT8_QMAX, INT8_QMAX)                # rint = round half to even
    return q.astype(np.int8), scales


def dequantize_int8(q: np.ndarray, scales: np.ndarray, quant: QuantMode) -> np.ndarray:
    """(q int8, scales (n,) float32) -> float32 tensor of q's shape."""
    q = np.asarray(q)
    s = _broadcast(np.asarray(scales, dtype=np.float32), q.ndim, quant)
    return q.astype(np.float32) * s


# ---- the whole wire, for tests and wire_sim's reference -------------------------------------------------------------
def round_trip(x: np.ndarray, dtype: str = "fp32", quant: str | None = None) -> np.ndarray:
    """What the vehicle side receives for tensor x: encode then decode the values only (no framing)."""
    d, q = resolve_modes(dtype, quant)
    x = np.asarray(x, dtype=np.float32)
    if d is WireDtype.FP32:
        return x.copy()
    if d is WireDtype.FP16:
        return from_fp16(to_fp16(x))
    qi, scales = quantize_int8(x, q)
    return dequantize_int8(qi, scales, q)
