"""Quantization error bounds as stated in msg_codec/quantize.py, and wire_sim (torch) == quantize (numpy) bit for bit."""
from __future__ import annotations

import numpy as np
import pytest
import torch

from emiff_core.model.wire_sim import simulate_wire
from msg_codec.errors import InvalidFrame, InvalidValue
from msg_codec.quantize import (QuantMode, WireDtype, dequantize_int8, int8_scales, quantize_int8, resolve_modes,
                                round_trip, to_fp16)

INT8_SLACK = 0.5 + 2.0 ** -16        # |x - deq| <= scale * (1/2 + 2^-16): scale/2 plus float32 rounding


def with_outliers(shape, seed=0) -> np.ndarray:
    """Heavy-tailed post-ReLU-like data, a few huge outliers, one all-zero channel, channels of different range."""
    rng = np.random.default_rng(seed)
    C = shape[-3]
    x = rng.standard_t(df=3, size=shape) * np.geomspace(1e-3, 1e2, C).reshape(C, 1, 1)
    flat = x.reshape(-1)
    flat[rng.choice(flat.size, 5, replace=False)] *= 1e3
    x[..., 1, :, :] = 0.0
    return x.astype(np.float32)


# ---- fp16 ------------------------------------------------------------------------------------------------------
def test_fp16_bounds():
    rng = np.random.default_rng(1)
    normal = (rng.choice([-1, 1], 20000) * np.exp(rng.uniform(np.log(2.0 ** -14), np.log(65504.0), 20000)))
    sub = rng.uniform(-2.0 ** -14, 2.0 ** -14, 20000)
    for x, rel, absb in ((normal.astype(np.float32), 2.0 ** -11, 0.0), (sub.astype(np.float32), 0.0, 2.0 ** -25)):
        y = round_trip(x.reshape(1, 1, 1, -1), "fp16").reshape(-1)
        err = np.abs(x.astype(np.float64) - y.astype(np.float64))
        assert (err <= rel * np.abs(x.astype(np.float64)) + absb).all(), float(err.max())
        assert err.max() > 0.5 * (rel * np.abs(x).max() if rel else absb) * 1e-3   # really rounded


def test_fp16_refuses_overflow():
    x = np.array([[[1.0, 70000.0]]], dtype=np.float32)
    with pytest.raises(InvalidFrame, match="70000"):
        to_fp16(x)
    assert to_fp16(np.array([65504.0], np.float32))[0] == 65504.0


# ---- int8 ------------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("shape", [(16, 9, 13), (1, 8, 68, 120)])
@pytest.mark.parametrize("quant", [QuantMode.PER_TENSOR, QuantMode.PER_CHANNEL])
def test_int8_bound_with_outliers(quant, shape):
    x = with_outliers(shape)
    q, scales = quantize_int8(x, quant)
    assert q.dtype == np.int8 and q.shape == x.shape and q.min() >= -127
    deq = dequantize_int8(q, scales, quant)
    C = shape[-3]
    ax = len(shape) - 3
    s = (np.broadcast_to(scales, (C,)) if quant is QuantMode.PER_TENSOR else scales).astype(np.float64)
    s_el = np.expand_dims(s, tuple(i for i in range(len(shape)) if i != ax))              # per element's scale
    err = np.abs(x.astype(np.float64) - deq.astype(np.float64))
    assert (err <= s_el * INT8_SLACK).all(), float((err / np.maximum(s_el, 1e-30)).max())
    amax = np.abs(np.moveaxis(x, ax, 0)).reshape(C, -1).max(axis=1)
    if quant is QuantMode.PER_CHANNEL:
        assert scales.shape == (C,) and np.allclose(scales, amax / 127, rtol=1e-6)
        assert (np.moveaxis(deq, ax, 0)[1] == 0).all() and scales[1] == 0          # zero channel stays exact
        # each channel uses the full range: its max maps to +-127
        qa = np.abs(np.moveaxis(q, ax, 0)).reshape(C, -1).max(axis=1)
        assert (qa[amax > 0] == 127).all()
    else:
        assert scales.shape == (1,) and np.isclose(scales[0], amax.max() / 127, rtol=1e-6)


def test_per_channel_beats_per_tensor_on_small_channels():
    x = with_outliers((16, 9, 13))
    e_pt = np.abs(round_trip(x, "int8", "per-tensor") - x)[0].max()
    e_pc = np.abs(round_trip(x, "int8", "per-channel") - x)[0].max()
    assert e_pc < e_pt / 100                                       # channel 0 is 1e5 times smaller than the largest


def test_int8_rounds_half_to_even():
    x = np.zeros((1, 1, 1, 6), np.float32)
    x[0, 0, 0] = [0.5, 1.5, 2.5, -0.5, -2.5, 127.0]                # max 127 -> scale exactly 1.0
    q, scales = quantize_int8(x, QuantMode.PER_TENSOR)
    assert scales[0] == 1.0 and q.ravel().tolist() == [0, 2, 2, 0, -2, 127]


def test_mode_pairs():
    assert resolve_modes("int8", None) == (WireDtype.INT8, QuantMode.PER_CHANNEL)
    assert resolve_modes("fp16", None) == (WireDtype.FP16, QuantMode.NONE)
    for d, q in (("int8", "none"), ("fp32", "per-tensor"), ("fp8", None), ("int8", "per-row")):
        with pytest.raises(InvalidFrame):
            resolve_modes(d, q)
    with pytest.raises(InvalidFrame):
        int8_scales(np.zeros((2, 3), np.float32), QuantMode.PER_CHANNEL)


# ---- wire_sim (torch) == quantize (numpy), bit for bit --------------------------------------------------------------
@pytest.mark.parametrize("dtype,quant", [("fp32", "none"), ("fp16", "none"), ("int8", "per-tensor"),
                                         ("int8", "per-channel")])
def test_wire_sim_equals_numpy(dtype, quant):
    B = 3
    x = np.stack([with_outliers((8, 17, 23), seed=s) for s in range(B)])         # (B, C, H, W)
    x[0, 2, 0, :4] = [2.0 ** -20, -2.0 ** -24, 3e-8, 6.1e-5]                       # fp16 subnormals
    x[1, 3] = np.round(x[1, 3] * 4) / 4                                           # many rounding ties
    if dtype == "fp16":
        x[np.abs(x) > 6e4] = 6e4                                                  # keep within fp16's range
    y = simulate_wire(torch.from_numpy(x), dtype, quant).numpy()
    # the wire carries one sample per message: numpy quantizes each (1, C, H, W) on its own
    ref = np.concatenate([round_trip(x[b:b + 1], dtype, None if quant == "none" else quant) for b in range(B)])
    assert y.dtype == np.float32 and y.view(np.uint32).tobytes() == ref.view(np.uint32).tobytes()
    if dtype != "fp32":
        assert not np.array_equal(y, x)


def test_wire_sim_straight_through_gradient():
    x = torch.from_numpy(with_outliers((4, 5, 6))[None] / 1e3).requires_grad_(True)
    for dtype, quant in (("fp16", "none"), ("int8", "per-channel"), (WireDtype.INT8, QuantMode.PER_TENSOR)):
        x.grad = None
        y = simulate_wire(x, dtype, quant)
        (y * 3.0).sum().backward()
        assert torch.equal(x.grad, torch.full_like(x, 3.0))
    assert simulate_wire(x, "fp32", "none") is x


def test_wire_sim_rejects_bad_args():
    x = torch.zeros(1, 2, 3, 4)
    for args in (("int8", "none"), ("fp16", "per-channel"), ("bf16", "none")):
        with pytest.raises(ValueError):
            simulate_wire(x, *args)
    with pytest.raises(ValueError, match="float32"):
        simulate_wire(x.double(), "fp16", "none")
    with pytest.raises(ValueError, match="B, C, H, W"):
        simulate_wire(x[0], "fp16", "none")
    with pytest.raises(ValueError, match="fp16 cannot hold"):               # as the encoder refuses it
        simulate_wire(torch.full((1, 1, 1, 2), 7e4), "fp16", "none")


def test_wire_setting_is_parsed_once_and_counts_what_the_frame_carries():
    """WireSetting: the one parser of the wire names (node parameter, --wire of train/eval, the detector), and its
    tensor_bytes is exactly the payload a frame stores without zstd."""
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    from msg_codec.feature_frame import CRC_SIZE, HEADER_SIZE, FeatureFrame, encode_frame
    from msg_codec.quantize import QuantMode, WireDtype, WireSetting
    assert WireSetting.parse(None) == WireSetting.parse("fp32") == WireSetting()
    assert WireSetting.parse("int8-per-channel", zstd=True) == WireSetting(WireDtype.INT8, QuantMode.PER_CHANNEL, True)
    for name in WireSetting.NAMES:
        w = WireSetting.parse(name)
        assert w.name == name and w.lossy == (name != "fp32") and WireSetting.parse(w) is w
    for bad in ("int4", "int8", "fp16-per-tensor", ""):
        with pytest.raises(InvalidValue, match=repr(bad)):
            WireSetting.parse(bad)
    assert WireSetting.parse("int8-per-tensor", True).format == "emiff/v1;int8-per-tensor+zstd"
    x = np.random.default_rng(0).normal(size=(1, 3, 5, 7)).astype(np.float32)
    frame = FeatureFrame(x, np.eye(3), (70, 50), (0.5, 0.5), (20, 28), np.eye(4), 1)
    for name in WireSetting.NAMES:
        w = WireSetting.parse(name)
        data = encode_frame(frame, w.dtype, w.quant, w.zstd)
        assert w.tensor_bytes(x.shape) == len(data) - HEADER_SIZE - CRC_SIZE, name
    assert WireSetting().tensor_bytes((1, 1, 68, 120)) == 32640                 # the paper's f_T in fp32
    assert EmiffDetector(resolve("tiny"), "fp16").wire == WireSetting(WireDtype.FP16)
