"""The infrastructure node's work as plain functions (no rclpy): load the half, run it, build the frame.

JPEG bytes -> prepare_image (the same test-time pipeline as offline inference, emiff_core/data/pipeline.py)
-> InfraHalf (backbone, FPN P2, FC encoder: docs/model.md) -> f_T (1, c, h, w) -> msg_codec feature
frame with the camera it came from (docs/architecture.md#the-feature-frame).
"""
from __future__ import annotations

import time
from dataclasses import dataclass

import numpy as np
import torch

from emiff_core.checkpoint import CheckpointError, load_half_checkpoint
from emiff_core.data.pipeline import decode_image, prepare_image
from emiff_core.model.config import ModelConfig
from emiff_core.model.infra_half import InfraHalf
from msg_codec.errors import CodecError
from msg_codec.feature_frame import CRC_SIZE, HEADER_SIZE, FeatureFrame, encode_frame
from msg_codec.quantize import WireSetting


class InfraNodeError(ValueError):
    """Root of the infrastructure node's errors."""


class SetupError(InfraNodeError):
    """A node parameter that cannot work (checkpoint, preset, device, wire); one line, names the parameter."""


def parse_wire(wire: str, zstd: bool) -> WireSetting:
    """The node's `wire` and `zstd` parameters -> WireSetting; SetupError names the parameter."""
    try:
        return WireSetting.parse(wire, zstd)
    except CodecError as e:
        raise SetupError(f"parameter {e}") from None


def load_model(checkpoint: str, preset: str, device: str, fast: bool = False,
               warm: bool = False, bf16: bool = False) -> tuple[ModelConfig, InfraHalf]:
    """Checkpoint ('' = the shipped one) -> (cfg, InfraHalf in eval mode on device); preset '' = the checkpoint's.
    fast: the exact fast path (emiff_core/model/accelerate.py), bf16: its conv-heavy modules in bf16 (not
    exact); warm: one dummy frame first, so the first
    real frame costs what every frame costs (and the fast path's trace is made)."""
    try:
        cfg, model = load_half_checkpoint(InfraHalf, checkpoint, preset, device)
    except CheckpointError as e:
        raise SetupError(str(e)) from None
    if bf16 and not fast:
        raise SetupError("parameter bf16: needs fast:=true (the bf16 modules are part of the fast path)")
    if fast:
        from emiff_core.model.accelerate import FastOptions, accelerate
        model = accelerate(model, FastOptions(bf16=bf16))
    if warm:
        import cv2
        w, h = cfg.image_size
        jpeg = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()
        K = np.array([[w, 0.0, w / 2], [0.0, w, h / 2], [0.0, 0.0, 1.0]])
        run_infra(cfg, model, InfraInput(jpeg, K, (w, h), np.eye(4), 0), 0, WireSetting())
    return cfg, model


def load_signer(key_file: str):
    """Parameter sign_key: '' -> None (unsigned frames), else a msg_codec.signing.Signer."""
    if not key_file:
        return None
    from msg_codec.signing import KeyFileError, Signer
    try:
        return Signer(key_file)
    except KeyFileError as e:
        raise SetupError(f"parameter sign_key: {e}") from None


@dataclass(frozen=True)
class InfraInput:
    """One complete infrastructure frame (image + camera_info + pose, equal stamps)."""
    jpeg: bytes
    K: np.ndarray               # (3, 3) float64
    image_wh: tuple[int, int]   # stored size from CameraInfo
    T_world_cam: np.ndarray     # (4, 4) float64, T_world<-infrastructure_camera
    stamp_ns: int


@dataclass(frozen=True)
class InfraOutput:
    frame: bytes
    payload_bytes: int          # tensor (+ int8 scales) as stored in the frame
    model_ms: float
    timings_ms: dict[str, float]


@torch.no_grad()
def run_infra(cfg: ModelConfig, model: torch.nn.Module, inp: InfraInput, seq: int, wire: WireSetting) -> InfraOutput:
    """One frame through InfraHalf and the codec; timings per stage in ms."""
    dev = next(model.parameters()).device
    t0 = time.perf_counter()
    bgr = decode_image(inp.jpeg, "infrastructure image")                # (H, W, 3) uint8
    td = time.perf_counter()
    x, scale, _img_w, pad_hw = prepare_image(bgr, cfg)                 # (1, 3, H_pad, W_pad)
    t1 = time.perf_counter()
    f_T = model(x.to(dev))                                              # (1, c, h, w)
    f_np = f_T.float().cpu().numpy()
    t2 = time.perf_counter()
    frame = FeatureFrame(tensor=np.ascontiguousarray(f_np, dtype=np.float32), K=np.asarray(inp.K, np.float64),
                         image_wh=tuple(int(v) for v in inp.image_wh), scale_wh=tuple(float(s) for s in scale),
                         pad_hw=tuple(int(v) for v in pad_hw), T_world_cam=np.asarray(inp.T_world_cam, np.float64),
                         stamp_ns=int(inp.stamp_ns), seq=int(seq) % 2**32)
    data = encode_frame(frame, wire.dtype, wire.quant, wire.zstd)
    t3 = time.perf_counter()
    payload = len(data) - HEADER_SIZE - CRC_SIZE       # int8 scales + tensor as stored (after zstd if on)
    ms = {"decode_ms": 1e3 * (td - t0), "prepare_ms": 1e3 * (t1 - td), "model_ms": 1e3 * (t2 - t1),
          "encode_ms": 1e3 * (t3 - t2)}
    return InfraOutput(data, payload, ms["model_ms"], ms)
