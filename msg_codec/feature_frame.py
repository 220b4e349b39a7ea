"""The feature frame: one self-contained, versioned binary record per infrastructure frame (docs/architecture.md#topics-frames-and-stamps).

It travels as the `data` of a sensor_msgs/CompressedImage on /infrastructure/emiff/feature, so "bytes per
message" is all of it. Layout, little-endian, version 1:

  offset size  field
       0    4  magic b"EMFF"
       4    2  version u16 (= 1)
       6    2  flags u16: bit 0 = payload is zstd-compressed (lossless); other bits must be 0
       8    1  dtype code u8: 1 fp32, 2 fp16, 3 int8
       9    1  quant code u8: 0 none, 1 int8 per-tensor, 2 int8 per-channel (over C)
      10    1  ndim u8 (3: (C, H, W) or 4: (1, C, H, W))
      11    1  reserved u8 (= 0)
      12   16  shape: 4 x u32, unused trailing slots 0
      28   72  K: 3x3 float64, row-major (infrastructure camera intrinsics of the resized image's source)
     100    8  image_wh: 2 x u32, stored image size (w, h)
     108   16  scale_wh: 2 x float64, resize scale (sw, sh) applied by the encoder
     124    8  pad_hw: 2 x u32, padded network input size (H_pad, W_pad)
     132  128  T_world_cam: 4x4 float64, row-major, T_world<-infrastructure_camera
     260    8  stamp_ns i64 (capture time, ns)
     268    4  seq u32
     272    4  n_scales u32 (0 for fp32/fp16, 1 per-tensor, C per-channel)
     276    4  payload_len u32 (bytes stored, after zstd if flagged)
     280  4*n  scales: n_scales x float32
       ..   p  payload: the tensor, C order, in the wire dtype (zstd frame of it if flagged)
       ..   4  CRC32 (zlib) over every byte before it

Decoding treats the bytes as untrusted: no pickle, no eval, every declared size checked against `Limits` before
anything is allocated, every length against the bytes present, zstd inflated only up to the declared size.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np
import zstandard

from msg_codec import errors as E
from msg_codec.quantize import (QuantMode, WireDtype, dequantize_int8, from_fp16, quantize_int8, resolve_modes,
                                to_fp16)

MAGIC = b"EMFF"
VERSION = 1
FLAG_ZSTD = 0x0001
# The header of the layout table above, field by field: (name, struct format, number of values).
_LAYOUT = (("magic", "4s", 1), ("version", "H", 1), ("flags", "H", 1), ("dtype", "B", 1), ("quant", "B", 1),
           ("ndim", "B", 1), ("reserved", "B", 1), ("shape", "4I", 4), ("K", "9d", 9), ("image_wh", "2I", 2),
           ("scale_wh", "2d", 2), ("pad_hw", "2I", 2), ("T_world_cam", "16d", 16), ("stamp_ns", "q", 1),
           ("seq", "I", 1), ("n_scales", "I", 1), ("payload_len", "I", 1))
_HEADER = struct.Struct("<" + "".join(fmt for _, fmt, _ in _LAYOUT))
HEADER_SIZE = _HEADER.size  # 280
CRC_SIZE = 4
FORMAT_PREFIX = "emiff"

_DTYPE_CODE = {WireDtype.FP32: 1, WireDtype.FP16: 2, WireDtype.INT8: 3}
_QUANT_CODE = {QuantMode.NONE: 0, QuantMode.PER_TENSOR: 1, QuantMode.PER_CHANNEL: 2}
_CODE_DTYPE = {v: k for k, v in _DTYPE_CODE.items()}
_CODE_QUANT = {v: k for k, v in _QUANT_CODE.items()}
_ITEMSIZE = {WireDtype.FP32: 4, WireDtype.FP16: 2, WireDtype.INT8: 1}
_NP_WIRE = {WireDtype.FP32: np.dtype("<f4"), WireDtype.FP16: np.dtype("<f2"), WireDtype.INT8: np.dtype("i1")}


@dataclass(frozen=True)
class Limits:
    """What a decoder accepts; checked on the DECLARED sizes, before allocating.

    The defaults leave ~500x headroom over the paper tensor (1, 1, 68, 120) = 8,160 values = 32,640 B fp32.
    max_dim:      largest single dimension.
    max_elements: largest element count (C*H*W).
    max_bytes:    largest tensor in bytes, both as stored (payload, before and after zstd) and decoded (float32).
    """
    max_dim: int = 16384
    max_elements: int = 1 << 22      # 4,194,304 values
    max_bytes: int = 16 << 20        # 16 MiB


@dataclass
class FeatureFrame:
    """One infrastructure feature with the camera it came from (docs/architecture.md#the-feature-frame).

    tensor      (C, H, W) or (1, C, H, W) float32: the FC encoder output f_T (post-ReLU in EMIFF)
    K           (3, 3) float64 infrastructure camera intrinsics
    image_wh    stored image size (w, h) in pixels
    scale_wh    resize scale (sw, sh) the encoder applied to the image
    pad_hw      padded network input size (H_pad, W_pad)
    T_world_cam (4, 4) float64 T_world<-infrastructure_camera
    stamp_ns    capture time (infrastructure image_timestamp) in ns
    seq         sequence number (u32)
    """
    tensor: np.ndarray
    K: np.ndarray
    image_wh: tuple[int, int]
    scale_wh: tuple[float, float]
    pad_hw: tuple[int, int]
    T_world_cam: np.ndarray
    stamp_ns: int
    seq: int = 0


# ---- encoding --------------------------------------------------------------------------------------------------------
def _check_frame(f: FeatureFrame, limits: Limits) -> None:
    t = f.tensor
    if not isinstance(t, np.ndarray) or t.dtype != np.float32:
        raise E.InvalidFrame(f"tensor: expected a float32 numpy array, got {type(t).__name__} "
                             f"{getattr(t, 'dtype', '')}")
    if t.ndim not in (3, 4) or (t.ndim == 4 and t.shape[0] != 1) or 0 in t.shape:
        raise E.InvalidFrame(f"tensor shape {t.shape}: expected (C, H, W) or (1, C, H, W), no zero dims")
    if max(t.shape) > limits.max_dim or t.size > limits.max_elements or t.size * 4 > limits.max_bytes:
        raise E.InvalidFrame(f"tensor shape {t.shape} exceeds {limits}")
    for name, a, shape in (("K", f.K, (3, 3)), ("T_world_cam", f.T_world_cam, (4, 4)),
                           ("scale_wh", f.scale_wh, (2,))):
        a = np.asarray(a)
        if a.shape != shape or not np.isfinite(a).all():
            raise E.InvalidFrame(f"{name}: expected finite {shape}, got shape {a.shape} {a.ravel()[:16].tolist()}")
    if not np.isfinite(t).all():
        raise E.InvalidFrame(f"tensor: {int(np.size(t) - np.isfinite(t).sum())} non-finite values")
    ints = {"image_wh": (f.image_wh, 2, 0, 2**32 - 1), "pad_hw": (f.pad_hw, 2, 0, 2**32 - 1),
            "stamp_ns": ((f.stamp_ns,), 1, -2**63, 2**63 - 1), "seq": ((f.seq,), 1, 0, 2**32 - 1)}
    for name, (v, n, lo, hi) in ints.items():
        ok = len(v) == n and all(isinstance(x, (int, np.integer)) and lo <= x <= hi for x in v)
        if not ok:
            raise E.InvalidFrame(f"{name} {v!r}: expected {n} integer(s) in [{lo}, {hi}]")


def encode_frame(frame: FeatureFrame, dtype: str = "fp32", quant: str | None = None, zstd: bool = False,
                 zstd_level: int = 3, limits: Limits = Limits()) -> bytes:
    """FeatureFrame -> frame bytes. quant=None: `none` for fp32/fp16, `per-channel` for int8.

    Refuses (InvalidFrame) what the decoder with the same `limits` would refuse, and values fp16 cannot hold.
    """
    d, q = resolve_modes(dtype, quant)
    _check_frame(frame, limits)
    t = frame.tensor
    scales = np.zeros(0, dtype="<f4")
    if d is WireDtype.FP32:
        raw = t.astype("<f4").tobytes()
    elif d is WireDtype.FP16:
        raw = to_fp16(t).astype("<f2").tobytes()
    else:
        qi, scales = quantize_int8(t, q)
        raw, scales = qi.tobytes(), scales.astype("<f4")
    payload = zstandard.ZstdCompressor(level=zstd_level).compress(raw) if zstd else raw
    fields = {"magic": MAGIC, "version": VERSION, "flags": FLAG_ZSTD if zstd else 0, "dtype": _DTYPE_CODE[d],
              "quant": _QUANT_CODE[q], "ndim": t.ndim, "reserved": 0, "shape": tuple(t.shape) + (0,) * (4 - t.ndim),
              "K": np.asarray(frame.K, dtype=np.float64).ravel(), "image_wh": tuple(map(int, frame.image_wh)),
              "scale_wh": tuple(map(float, frame.scale_wh)), "pad_hw": tuple(map(int, frame.pad_hw)),
              "T_world_cam": np.asarray(frame.T_world_cam, dtype=np.float64).ravel(),
              "stamp_ns": int(frame.stamp_ns), "seq": int(frame.seq), "n_scales": scales.size,
              "payload_len": len(payload)}
    header = _HEADER.pack(*(v for name, _, n in _LAYOUT
                            for v in ((fields[name],) if n == 1 else tuple(fields[name]))))
    body = b"".join((header, scales.tobytes(), payload))
    return body + struct.pack("<I", zlib.crc32(body))


# ---- decoding --------------------------------------------------------------------------------------------------------
@dataclass(frozen=True)
class _Header:
    flags: int
    dtype: WireDtype
    quant: QuantMode
    shape: tuple[int, ...]
    fields: dict             # every header field by name (_LAYOUT), for the metadata
    n_scales: int
    payload_len: int


def _unpack_header(mv: memoryview) -> dict:
    """name -> value (a tuple for the multi-value fields), in _LAYOUT order."""
    v = _HEADER.unpack_from(mv, 0)
    out, i = {}, 0
    for name, _, n in _LAYOUT:
        out[name] = v[i] if n == 1 else v[i:i + n]
        i += n
    return out


def _parse_header(mv: memoryview) -> _Header:
    if len(mv) < HEADER_SIZE:
        raise E.FrameTooShort(f"frame is {len(mv)} B, shorter than the {HEADER_SIZE} B header")
    f = _unpack_header(mv)
    magic, version, flags, dcode, qcode, ndim, reserved = (f[k] for k in ("magic", "version", "flags", "dtype",
                                                                          "quant", "ndim", "reserved"))
    if magic != MAGIC:
        raise E.BadMagic(f"magic {bytes(magic)!r}: expected {MAGIC!r}")
    if version != VERSION:
        raise E.UnsupportedVersion(f"frame version {version}: this decoder reads version {VERSION} only")
    if dcode not in _CODE_DTYPE:
        raise E.BadHeaderField(f"dtype code {dcode}: expected one of {sorted(_CODE_DTYPE)} (1 fp32, 2 fp16, 3 int8)")
    if qcode not in _CODE_QUANT:
        raise E.BadHeaderField(f"quant code {qcode}: expected one of {sorted(_CODE_QUANT)}")
    d, q = _CODE_DTYPE[dcode], _CODE_QUANT[qcode]
    if (d is WireDtype.INT8) == (q is QuantMode.NONE):
        raise E.BadHeaderField(f"quant {q.value!r} does not go with dtype {d.value!r}")
    if flags & ~FLAG_ZSTD or reserved:
        raise E.BadHeaderField(f"flags 0x{flags:04x} / reserved {reserved}: unknown bits set (known: 0x0001 zstd)")
    dims = f["shape"]
    if not 3 <= ndim <= 4 or any(dims[ndim:]):
        raise E.ShapeError(f"ndim {ndim} with dims {list(dims)}: expected ndim 3 or 4 and unused slots 0")
    return _Header(flags, d, q, tuple(dims[:ndim]), f, f["n_scales"], f["payload_len"])


def _check_shape(h: _Header, limits: Limits) -> int:
    """Declared sizes against `limits`; returns the raw payload size. Nothing is allocated yet."""
    shape = h.shape
    if 0 in shape or max(shape) > limits.max_dim or (len(shape) == 4 and shape[0] != 1):
        raise E.ShapeError(f"shape {shape}: expected dims in 1..{limits.max_dim} and batch 1")
    n = int(np.prod(shape, dtype=np.int64))
    raw = n * _ITEMSIZE[h.dtype]
    if n > limits.max_elements or 4 * n > limits.max_bytes or h.payload_len > limits.max_bytes:
        raise E.LimitExceeded(f"shape {shape} = {n} values ({4 * n} B as float32, payload {h.payload_len} B): "
                              f"limits are {limits.max_elements} values, {limits.max_bytes} B")
    want = {QuantMode.NONE: 0, QuantMode.PER_TENSOR: 1,
            QuantMode.PER_CHANNEL: shape[len(shape) - 3]}[h.quant]
    if h.n_scales != want:
        raise E.BadHeaderField(f"n_scales {h.n_scales}: {h.quant.value} on shape {shape} needs {want}")
    if not h.flags & FLAG_ZSTD and h.payload_len != raw:
        raise E.LengthMismatch(f"payload_len {h.payload_len} B: shape {shape} {h.dtype.value} needs {raw} B")
    return raw


def _check_lengths(h: _Header, mv: memoryview) -> None:
    want = HEADER_SIZE + 4 * h.n_scales + h.payload_len + CRC_SIZE
    if len(mv) < want:
        raise E.TruncatedFrame(f"frame is {len(mv)} B, header declares {want} B")
    if len(mv) > want:
        raise E.TrailingBytes(f"frame is {len(mv)} B, header declares {want} B ({len(mv) - want} trailing)")
    stored, = struct.unpack_from("<I", mv, want - CRC_SIZE)
    actual = zlib.crc32(mv[:want - CRC_SIZE])
    if stored != actual:
        raise E.ChecksumMismatch(f"CRC32 0x{actual:08x} over {want - CRC_SIZE} B, frame stores 0x{stored:08x}")


def _inflate(comp: memoryview, size: int) -> bytes:
    """zstd payload -> exactly `size` bytes; never inflates more than size + 1 bytes (zstd bomb)."""
    try:
        declared = zstandard.frame_content_size(comp)
        if declared >= 0 and declared != size:
            raise E.DecompressionError(f"zstd frame declares {declared} B, header shape needs {size} B")
        # the window never needs to exceed the content: bounds the decoder's own memory too
        dctx = zstandard.ZstdDecompressor(max_window_size=max(1 << 10, 1 << max(size - 1, 1).bit_length()))
        with dctx.stream_reader(comp, read_across_frames=False) as r:
            out = bytearray()
            while len(out) <= size:
                chunk = r.read(size + 1 - len(out))
                if not chunk:
                    break
                out += chunk
    except zstandard.ZstdError as exc:
        raise E.DecompressionError(f"zstd payload of {len(comp)} B: {exc}") from None
    if len(out) != size:
        got = f"more than {size}" if len(out) > size else str(len(out))
        raise E.DecompressionError(f"zstd payload inflates to {got} B, header shape needs {size} B")
    return bytes(out)


def _finite(name: str, a: np.ndarray) -> None:
    bad = ~np.isfinite(a)
    if bad.any():
        i = int(np.flatnonzero(bad)[0])
        raise E.NonFiniteValue(f"{name}: {int(bad.sum())} non-finite values, first at flat index {i} "
                               f"({float(a.ravel()[i])!r})")


def decode_frame(data: bytes | bytearray | memoryview, limits: Limits = Limits()) -> FeatureFrame:
    """Frame bytes (untrusted) -> FeatureFrame with a float32 (dequantized) tensor. Raises a CodecError subclass."""
    mv = memoryview(data).cast("B") if memoryview(data).format != "B" else memoryview(data)
    h = _parse_header(mv)
    raw_size = _check_shape(h, limits)
    _check_lengths(h, mv)
    off = HEADER_SIZE + 4 * h.n_scales
    scales = np.frombuffer(mv[HEADER_SIZE:off], dtype="<f4").astype(np.float32)
    payload = mv[off:off + h.payload_len]
    raw = _inflate(payload, raw_size) if h.flags & FLAG_ZSTD else payload
    values = np.frombuffer(raw, dtype=_NP_WIRE[h.dtype]).reshape(h.shape)
    f = h.fields
    K = np.array(f["K"], dtype=np.float64).reshape(3, 3)
    T = np.array(f["T_world_cam"], dtype=np.float64).reshape(4, 4)
    _finite("K", K)
    _finite("T_world_cam", T)
    _finite("scale_wh", np.array(f["scale_wh"]))
    _finite("scales", scales)
    if (scales < 0).any():
        raise E.InvalidValue(f"scales: negative value {float(scales.min())!r}; symmetric int8 scales are >= 0")
    if h.dtype is WireDtype.FP32:
        tensor = values.astype(np.float32)                                 # copy: writeable, native order
    elif h.dtype is WireDtype.FP16:
        tensor = from_fp16(values)
    else:
        tensor = dequantize_int8(values, scales, h.quant)
    _finite("tensor", tensor)
    return FeatureFrame(tensor=tensor, K=K, image_wh=tuple(f["image_wh"]), scale_wh=tuple(f["scale_wh"]),
                        pad_hw=tuple(f["pad_hw"]), T_world_cam=T, stamp_ns=f["stamp_ns"], seq=f["seq"])


# ---- the CompressedImage carrier -------------------------------------------------------------------------------------
def frame_format(dtype: str = "fp32", quant: str | None = None, zstd: bool = False) -> str:
    """The CompressedImage `format`: "emiff/v1;fp32", "emiff/v1;fp16+zstd", "emiff/v1;int8-per-channel+zstd"."""
    d, q = resolve_modes(dtype, quant)
    body = d.value if q is QuantMode.NONE else f"{d.value}-{q.value}"
    return f"{FORMAT_PREFIX}/v{VERSION};{body}{'+zstd' if zstd else ''}"


_PAIRS = ((WireDtype.FP32, QuantMode.NONE), (WireDtype.FP16, QuantMode.NONE),
          (WireDtype.INT8, QuantMode.PER_TENSOR), (WireDtype.INT8, QuantMode.PER_CHANNEL))


def frame_to_msg(frame_bytes: bytes, stamp_ns: int, frame_id: str = "infrastructure_camera",
                 fmt: str = "emiff/v1;fp32"):
    """Frame bytes -> sensor_msgs/CompressedImage. `data` gets bytes (a numpy array would be ~100x slower)."""
    from sensor_msgs.msg import CompressedImage

    from msg_codec.camera import ns_to_stamp
    if not fmt.startswith(FORMAT_PREFIX):
        raise E.FormatMismatch(f"format {fmt!r}: a feature frame's format starts with {FORMAT_PREFIX!r}")
    msg = CompressedImage()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.format = fmt
    msg.data = bytes(frame_bytes)
    return msg


def msg_to_frame_bytes(msg) -> bytes:
    """sensor_msgs/CompressedImage -> frame bytes, for decode_frame. FormatMismatch unless format starts 'emiff'."""
    if not msg.format.startswith(FORMAT_PREFIX):
        raise E.FormatMismatch(f"CompressedImage format {msg.format!r}: expected one starting with {FORMAT_PREFIX!r}")
    return bytes(msg.data)
