"""Bytes per message and encode/decode time of the feature frame, per wire mode (docs/architecture.md#topics-frames-and-stamps).

    .venv/bin/python bench/bench_codec.py [--runs 300] [--seed 0]

Shapes: the paper f_T (1, 1, 68, 120) and the `lite` preset's f_T, (1, channels // ccr, H_pad / (4 * 2^alpha),
W_pad / (4 * 2^alpha)) with (H_pad, W_pad) = image_size padded up to pad_divisor. The tensor is a smooth random
field, ReLU'd (the FC encoder output is post-ReLU): zstd's ratio depends on that content, so a second table shows
it on other contents. "frame" is encode_frame's bytes; "message" is the whole serialized CompressedImage
(rclpy serialize_message: CDR header, stamp, frame_id, format string, data). Times are medians of --runs runs.
"""
from __future__ import annotations

import argparse
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

from msg_codec.feature_frame import FeatureFrame, decode_frame, encode_frame, frame_format, frame_to_msg  # noqa: E402

MODES = [("fp32", None, False), ("fp32", None, True), ("fp16", None, False), ("fp16", None, True),
         ("int8", "per-tensor", False), ("int8", "per-channel", False), ("int8", "per-channel", True)]


def lite_shape() -> tuple[int, int, int, int]:
    from emiff_core.model.config import resolve
    cfg = resolve("lite")
    W, H = cfg.image_size
    d = cfg.pad_divisor
    H_pad, W_pad = -(-H // d) * d, -(-W // d) * d
    stride = 4 * 2 ** cfg.fc_layers                                   # P2 (stride 4), then alpha stride-2 convs
    return 1, cfg.fc_channels, H_pad // stride, W_pad // stride


def smooth_relu_field(shape, rng, sigma_px: float = 3.0) -> np.ndarray:
    """White noise low-passed with a Gaussian (FFT), unit variance, shifted so ~55 % is zeroed by the ReLU."""
    H, W = shape[-2:]
    noise = rng.normal(size=shape)
    fy, fx = np.fft.fftfreq(H)[:, None], np.fft.rfftfreq(W)[None, :]
    gain = np.exp(-2 * (np.pi * sigma_px) ** 2 * (fx ** 2 + fy ** 2))
    x = np.fft.irfft2(np.fft.rfft2(noise) * gain, s=(H, W))
    x = (x - x.mean()) / x.std()
    return np.maximum(x - 0.12, 0).astype(np.float32) * 2.5


def median_us(fn, runs: int) -> float:
    times = []
    for _ in range(runs):
        t0 = time.perf_counter_ns()
        fn()
        times.append(time.perf_counter_ns() - t0)
    return float(np.median(times)) / 1e3


def frame_of(tensor: np.ndarray) -> FeatureFrame:
    T = np.eye(4)
    T[:3, 3] = [441234.1, 4427431.9, 37.1]
    K = np.array([[2183.4, 0, 940.6], [0, 2329.3, 567.6], [0, 0, 1]])
    return FeatureFrame(tensor, K, (1920, 1080), (0.5, 0.5), (544, 960), T, 1626155123456789012, 1)


def main_table(shapes: dict[str, tuple], rng, runs: int) -> list[str]:
    from rclpy.serialization import serialize_message
    rows = ["| shape | mode | tensor payload B | frame B | CompressedImage B | max abs err / max | encode us | decode us |",
            "|---|---|---|---|---|---|---|---|"]
    for label, shape in shapes.items():
        f = frame_of(smooth_relu_field(shape, rng))
        for dtype, quant, zstd in MODES:
            data = encode_frame(f, dtype, quant, zstd)
            fmt = frame_format(dtype, quant, zstd)
            msg = frame_to_msg(data, f.stamp_ns, "infrastructure_camera", fmt)
            payload = len(data) - 280 - 4 - (4 * f.tensor.shape[1] if quant == "per-channel" else
                                             4 if quant == "per-tensor" else 0)
            err = float(np.abs(decode_frame(data).tensor - f.tensor).max() / np.abs(f.tensor).max())
            enc = median_us(lambda: encode_frame(f, dtype, quant, zstd), runs)
            dec = median_us(lambda: decode_frame(data), runs)
            rows.append(f"| {label} {shape} | {fmt.split(';')[1]} | {payload} | {len(data)} | "
                        f"{len(serialize_message(msg))} | {err:.2e} | {enc:.0f} | {dec:.0f} |")
    return rows


def content_table(shape, rng) -> list[str]:
    contents = {"smooth field, ReLU (default)": smooth_relu_field(shape, rng),
                "smoother (sigma 8 px), ReLU": smooth_relu_field(shape, rng, 8.0),
                "white noise, ReLU": np.maximum(rng.normal(size=shape), 0).astype(np.float32),
                "white noise, no ReLU": rng.normal(size=shape).astype(np.float32)}
    rows = [f"| content {shape} | fp32 raw B | fp32+zstd B | fp16+zstd B | int8+zstd B |", "|---|---|---|---|---|"]
    for name, x in contents.items():
        f = frame_of(x)
        sizes = [len(encode_frame(f, d, q, z)) for d, q, z in (("fp32", None, False), ("fp32", None, True),
                                                                ("fp16", None, True), ("int8", None, True))]
        rows.append(f"| {name} | " + " | ".join(str(s) for s in sizes) + " |")
    return rows


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--runs", type=int, default=300)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    rng = np.random.default_rng(args.seed)
    shapes = {"paper": (1, 1, 68, 120), "lite": lite_shape()}
    print("\n".join(main_table(shapes, rng, args.runs)))
    print()
    print("\n".join(content_table(shapes["paper"], rng)))
    print("\nframe B = tensor payload + 280 B header + 4 B per int8 scale + 4 B CRC. zstd's ratio depends on content.")
    return 0


if __name__ == "__main__":
    sys.exit(main())
