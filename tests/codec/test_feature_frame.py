"""Feature frame: round trips for every wire mode, and one test per way untrusted bytes can be wrong."""
from __future__ import annotations

import struct
import tracemalloc
import zlib

import numpy as np
import pytest
import zstandard

from msg_codec import errors as E
from msg_codec.feature_frame import (HEADER_SIZE, FeatureFrame, Limits, decode_frame, encode_frame, frame_format,
                                     frame_to_msg, msg_to_frame_bytes)
from msg_codec.quantize import round_trip

MODES = [("fp32", None), ("fp16", None), ("int8", "per-tensor"), ("int8", "per-channel")]
SHAPES = [(1, 1, 68, 120), (16, 9, 13)]          # paper f_T, and a multi-channel (C, H, W) tensor
# header offsets (see the layout in feature_frame.py)
OFF_VERSION, OFF_DTYPE, OFF_QUANT, OFF_NDIM, OFF_DIMS = 4, 8, 9, 10, 12
OFF_K, OFF_STAMP, OFF_NSCALES, OFF_PAYLOAD_LEN = 28, 260, 272, 276


def make_frame(shape=(1, 1, 68, 120), seed=0) -> FeatureFrame:
    rng = np.random.default_rng(seed)
    x = np.maximum(rng.normal(0.0, 1.0, shape), 0).astype(np.float32)      # post-ReLU
    x.reshape(-1)[3] = 40.0                                                  # an outlier
    K = np.array([[2183.375019, 0, 940.590363], [0, 2329.297332, 567.568513], [0, 0, 1]]) + rng.normal(0, 1e-7, (3, 3))
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = [441234.123456789, 4427431.987654321, 37.1 + 1e-9]           # world metres, float64 digits
    return FeatureFrame(tensor=x, K=K, image_wh=(1920, 1080), scale_wh=(0.5, 0.50370370370370365),
                        pad_hw=(544, 960), T_world_cam=T, stamp_ns=1626155123456789012, seq=2**32 - 1)


def refix_crc(data: bytes) -> bytes:
    body = data[:-4]
    return body + struct.pack("<I", zlib.crc32(body))


def patch(data: bytes, offset: int, fmt: str, *values, fix_crc: bool = True) -> bytes:
    b = bytearray(data)
    struct.pack_into(fmt, b, offset, *values)
    return refix_crc(bytes(b)) if fix_crc else bytes(b)


# ---- round trips -----------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", SHAPES)
@pytest.mark.parametrize("zstd", [False, True])
@pytest.mark.parametrize("dtype,quant", MODES)
def test_round_trip(dtype, quant, zstd, shape):
    f = make_frame(shape)
    data = encode_frame(f, dtype, quant, zstd)
    g = decode_frame(data)
    assert g.tensor.dtype == np.float32 and g.tensor.shape == shape
    # the decoded values are exactly what the stated quantizer produces (fp32: the input itself)
    expected = f.tensor if dtype == "fp32" else round_trip(f.tensor, dtype, quant)
    assert g.tensor.tobytes() == expected.tobytes()
    if dtype != "fp32":
        assert not np.array_equal(g.tensor, f.tensor)          # really quantized
    assert g.K.tobytes() == f.K.tobytes() and g.T_world_cam.tobytes() == f.T_world_cam.tobytes()
    assert (g.image_wh, g.scale_wh, g.pad_hw, g.stamp_ns, g.seq) == (f.image_wh, f.scale_wh, f.pad_hw,
                                                                      f.stamp_ns, f.seq)


def test_sizes_and_zstd_is_lossless():
    f = make_frame()
    fp32 = encode_frame(f, "fp32")
    # paper: 68 x 120 fp32 = 32,640 B of tensor; the rest is the fixed header + CRC
    assert len(fp32) == HEADER_SIZE + 32640 + 4
    assert len(encode_frame(f, "int8", "per-channel")) == HEADER_SIZE + 4 + 8160 + 4
    assert len(encode_frame(f, "fp32", zstd=True)) < len(fp32)   # half the post-ReLU values are 0
    zeros = FeatureFrame(**{**f.__dict__, "tensor": np.zeros((3, 4, 5), np.float32)})
    g = decode_frame(encode_frame(zeros, "int8", "per-channel", zstd=True))
    assert np.array_equal(g.tensor, zeros.tensor)                # zero channels: scale 0, exact zeros


def test_stamp_extremes_and_writeable_tensor():
    f = make_frame((2, 3, 4))
    for stamp in (-2**63, 0, 2**63 - 1):
        f.stamp_ns = stamp
        g = decode_frame(encode_frame(f))
        assert g.stamp_ns == stamp
    g.tensor[0, 0, 0] = 1.0                                      # decoded tensors own their memory


# ---- encoding refuses what it cannot send ---------------------------------------------------------------------
def test_encode_refusals():
    f = make_frame((2, 3, 4))
    bad = {"tensor": f.tensor.astype(np.float64)}, {"tensor": np.zeros((2, 2, 3, 4), np.float32)}, \
        {"K": np.eye(4)}, {"T_world_cam": np.full((4, 4), np.nan)}, {"seq": -1}, {"image_wh": (1.5, 2)}
    for change in bad:
        with pytest.raises(E.InvalidFrame):
            encode_frame(FeatureFrame(**{**f.__dict__, **change}))
    nan = f.tensor.copy()
    nan[0, 0, 0] = np.nan
    with pytest.raises(E.InvalidFrame, match="non-finite"):
        encode_frame(FeatureFrame(**{**f.__dict__, "tensor": nan}))
    big = f.tensor * 1e5
    with pytest.raises(E.InvalidFrame, match="fp16 cannot hold"):
        encode_frame(FeatureFrame(**{**f.__dict__, "tensor": big}), "fp16")
    with pytest.raises(E.InvalidFrame, match="does not go with"):
        encode_frame(f, "int8", "none")
    with pytest.raises(E.InvalidFrame, match="wire dtype"):
        encode_frame(f, "bf16")
    with pytest.raises(E.InvalidFrame, match="exceeds"):
        encode_frame(f, limits=Limits(max_elements=10))


# ---- decoding failures, in check order -------------------------------------------------------------------------
def test_too_short_for_header():
    with pytest.raises(E.FrameTooShort, match=f"{HEADER_SIZE} B header"):
        decode_frame(encode_frame(make_frame())[:HEADER_SIZE - 1])


def test_wrong_magic():
    with pytest.raises(E.BadMagic, match="XXXX"):
        decode_frame(b"XXXX" + encode_frame(make_frame())[4:])


def test_future_version_refused_before_lengths():
    data = patch(encode_frame(make_frame()), OFF_VERSION, "<H", 2)[:-10]   # also truncated: version comes first
    with pytest.raises(E.UnsupportedVersion, match="version 2"):
        decode_frame(data)


def test_bad_dtype_and_quant_codes():
    data = encode_frame(make_frame())
    with pytest.raises(E.BadHeaderField, match="dtype code 9"):
        decode_frame(patch(data, OFF_DTYPE, "B", 9))
    with pytest.raises(E.BadHeaderField, match="quant code 7"):
        decode_frame(patch(data, OFF_QUANT, "B", 7))
    with pytest.raises(E.BadHeaderField, match="does not go with"):
        decode_frame(patch(data, OFF_QUANT, "B", 2))               # fp32 with per-channel scales
    with pytest.raises(E.BadHeaderField, match="flags"):
        decode_frame(patch(data, 6, "<H", 0x8000))


def test_absurd_shape():
    data = encode_frame(make_frame())
    with pytest.raises(E.ShapeError, match="ndim 7"):
        decode_frame(patch(data, OFF_NDIM, "B", 7))
    with pytest.raises(E.ShapeError, match="dims"):
        decode_frame(patch(data, OFF_DIMS, "<4I", 1, 0, 68, 120))
    with pytest.raises(E.ShapeError, match="batch 1"):
        decode_frame(patch(data, OFF_DIMS, "<4I", 2, 1, 68, 60))
    with pytest.raises(E.ShapeError):
        decode_frame(patch(data, OFF_DIMS, "<4I", 1, 1, 2**31, 1))


def _peak_bytes(fn) -> int:
    tracemalloc.start()
    try:
        fn()
    finally:
        peak = tracemalloc.get_traced_memory()[1]
        tracemalloc.stop()
    return peak


def test_frame_claiming_100MB_refused_before_allocation():
    # (1, 1, 5000, 5000) fp32 = 100 MB, with a payload_len to match, in a 33 KB frame
    data = patch(encode_frame(make_frame()), OFF_DIMS, "<4I", 1, 1, 5000, 5000)
    data = patch(data, OFF_PAYLOAD_LEN, "<I", 100_000_000)

    def refused(exc, limits):
        with pytest.raises(exc) as info:
            decode_frame(data, limits)
        return info

    peak = _peak_bytes(lambda: refused(E.LimitExceeded, Limits()))
    assert peak < 1 << 20, f"peak {peak} B"
    # with limits that allow it, the length check refuses it, still without allocating
    roomy = Limits(max_dim=10**5, max_elements=10**9, max_bytes=10**9)
    peak = _peak_bytes(lambda: refused(E.TruncatedFrame, roomy))
    assert peak < 1 << 20, f"peak {peak} B"


def test_truncated_and_trailing():
    data = encode_frame(make_frame(), "int8", "per-tensor")
    with pytest.raises(E.TruncatedFrame, match=f"frame is {len(data) - 1} B, header declares {len(data)} B"):
        decode_frame(data[:-1])
    with pytest.raises(E.TrailingBytes, match="3 trailing"):
        decode_frame(data + b"abc")
    with pytest.raises(E.LengthMismatch, match="payload_len"):   # uncompressed payload must match the shape
        decode_frame(patch(data, OFF_PAYLOAD_LEN, "<I", 8000))


def test_bad_checksum():
    data = bytearray(encode_frame(make_frame()))
    data[HEADER_SIZE + 100] ^= 0x01                              # one flipped bit in the payload
    with pytest.raises(E.ChecksumMismatch, match="CRC32"):
        decode_frame(bytes(data))
    with pytest.raises(E.ChecksumMismatch):
        decode_frame(patch(bytes(data), OFF_STAMP, "<q", 5, fix_crc=False))


def _zstd_frame(payload: bytes, shape=(1, 1, 68, 120)) -> bytes:
    """A well-formed fp32+zstd frame around an arbitrary zstd payload (CRC valid)."""
    data = encode_frame(make_frame(shape), "fp32", zstd=True)
    body = data[:HEADER_SIZE]
    body = body[:OFF_PAYLOAD_LEN] + struct.pack("<I", len(payload)) + body[OFF_PAYLOAD_LEN + 4:]
    return refix_crc(body + payload + b"\0\0\0\0")


def _stream_bomb(window_log: int | None) -> bytes:
    """100 MB of zeros streamed through the compressor (so no content size in its header)."""
    params = None if window_log is None else zstandard.ZstdCompressionParameters.from_level(1, window_log=window_log)
    cobj = zstandard.ZstdCompressor(level=1, compression_params=params).compressobj()
    bomb = b"".join(cobj.compress(bytes(1 << 20)) for _ in range(100)) + cobj.flush()
    assert len(bomb) < 1 << 20                                 # >= 100x expansion
    return bomb


@pytest.mark.parametrize("window_log,message", [
    (10, "inflates to more than 32640 B, header shape needs 32640 B"),   # small window: the bounded read stops it
    (None, "too much memory"),                                           # big window: refused by the window bound
])
def test_zstd_bomb(window_log, message):
    data = _zstd_frame(_stream_bomb(window_log))               # declared shape: 32,640 B
    peak = _peak_bytes(lambda: pytest.raises(E.DecompressionError, decode_frame, data))
    assert peak < 1 << 20, f"peak {peak} B"
    with pytest.raises(E.DecompressionError, match=message):
        decode_frame(data)


def test_zstd_declared_content_size_checked_first():
    honest = zstandard.ZstdCompressor().compress(bytes(10_000_000))
    peak = _peak_bytes(lambda: pytest.raises(E.DecompressionError, decode_frame, _zstd_frame(honest)))
    assert peak < 1 << 20, f"peak {peak} B"
    with pytest.raises(E.DecompressionError, match="declares 10000000 B"):
        decode_frame(_zstd_frame(honest))


def test_zstd_high_level_frames_decode():
    f = make_frame((64, 40, 60))                                 # 600 KB fp32: windows matter at high levels
    for level in (1, 3, 19):
        g = decode_frame(encode_frame(f, "fp32", zstd=True, zstd_level=level))
        assert np.array_equal(g.tensor, f.tensor)


def test_zstd_corrupt_or_short():
    with pytest.raises(E.DecompressionError):
        decode_frame(_zstd_frame(b"not a zstd frame at all"))
    short = zstandard.ZstdCompressor().compress(bytes(100))
    with pytest.raises(E.DecompressionError, match="needs 32640 B"):
        decode_frame(_zstd_frame(short))


def test_non_finite_values():
    data = encode_frame(make_frame(), "fp32")
    with pytest.raises(E.NonFiniteValue, match="tensor"):
        decode_frame(patch(data, HEADER_SIZE + 40, "<f", float("nan")))
    with pytest.raises(E.NonFiniteValue, match="K"):
        decode_frame(patch(data, OFF_K + 8, "<d", float("inf")))
    fp16 = encode_frame(make_frame(), "fp16")
    with pytest.raises(E.NonFiniteValue, match="tensor"):
        decode_frame(patch(fp16, HEADER_SIZE + 2, "<H", 0x7C00))          # fp16 +Inf
    int8 = encode_frame(make_frame((4, 5, 6)), "int8", "per-channel")
    with pytest.raises(E.NonFiniteValue, match="scales"):
        decode_frame(patch(int8, HEADER_SIZE + 4, "<f", float("nan")))
    with pytest.raises(E.InvalidValue, match="negative"):
        decode_frame(patch(int8, HEADER_SIZE, "<f", -0.5))


def test_scale_count_checked():
    int8 = encode_frame(make_frame((4, 5, 6)), "int8", "per-channel")
    with pytest.raises(E.BadHeaderField, match="n_scales 3"):
        decode_frame(patch(int8, OFF_NSCALES, "<I", 3))


def test_errors_are_one_line_codec_errors():
    data = encode_frame(make_frame())
    for bad in (data[:10], b"XXXX" + data[4:], data[:-1], data + b"x", patch(data, OFF_DTYPE, "B", 9)):
        with pytest.raises(E.CodecError) as info:
            decode_frame(bad)
        assert "\n" not in str(info.value) and any(ch.isdigit() or ch == "'" for ch in str(info.value))


# ---- format string and the CompressedImage carrier -------------------------------------------------------------
def test_frame_format():
    assert frame_format("fp32") == "emiff/v1;fp32"
    assert frame_format("int8", "per-channel", True) == "emiff/v1;int8-per-channel+zstd"
    assert frame_format("fp16", None, True) == "emiff/v1;fp16+zstd"
    assert frame_format("int8", "per-tensor") == "emiff/v1;int8-per-tensor"
    assert len({frame_format(d, q, z) for d, q in MODES for z in (False, True)}) == 2 * len(MODES)


def test_compressed_image_through_rclpy_serialization():
    from rclpy.serialization import deserialize_message, serialize_message
    from sensor_msgs.msg import CompressedImage

    f = make_frame()
    data = encode_frame(f, "int8", "per-channel", zstd=True)
    fmt = frame_format("int8", "per-channel", True)
    msg = frame_to_msg(data, f.stamp_ns, "infrastructure_camera", fmt)
    back = deserialize_message(serialize_message(msg), CompressedImage)
    assert back.format == fmt and back.header.frame_id == "infrastructure_camera"
    assert back.header.stamp.sec * 10**9 + back.header.stamp.nanosec == f.stamp_ns
    g = decode_frame(msg_to_frame_bytes(back))
    assert g.tensor.tobytes() == round_trip(f.tensor, "int8", "per-channel").tobytes()
    back.format = "jpeg"
    with pytest.raises(E.FormatMismatch, match="jpeg"):
        msg_to_frame_bytes(back)


def test_header_fields_sit_at_the_documented_offsets():
    """The named layout (_LAYOUT) is the offset table of the module docstring and docs/architecture.md."""
    import struct
    from msg_codec.feature_frame import _LAYOUT, HEADER_SIZE
    want = {"magic": 0, "version": 4, "flags": 6, "dtype": 8, "quant": 9, "ndim": 10, "reserved": 11, "shape": 12,
            "K": 28, "image_wh": 100, "scale_wh": 108, "pad_hw": 124, "T_world_cam": 132, "stamp_ns": 260,
            "seq": 268, "n_scales": 272, "payload_len": 276}
    fmt, got = "<", {}
    for name, f, _ in _LAYOUT:
        got[name] = struct.calcsize(fmt)
        fmt += f
    assert got == want and struct.calcsize(fmt) == HEADER_SIZE == 280
