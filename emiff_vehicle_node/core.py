"""The vehicle node's work as plain functions (no rclpy): decode and check a feature, build both camera
views, run VehicleHalf (FC decoder, MCA, CCM, voxel fusion, 3D neck, head, NMS: docs/model.md).

Geometry (docs/architecture.md#topics-frames-and-stamps), float64 until the ViewBatch: for a point X in vehicle_lidar,
  E_v = inv(T_world<-vehicle_camera) · T_world<-vehicle_lidar,  E_i = inv(T_world<-infrastructure_camera) · T_world<-vehicle_lidar.
World translations are thousands of metres; composing in float64 leaves E with tens of metres, which the
model's float32 views hold well (emiff_core/model/views.py).
"""
from __future__ import annotations

import time
from dataclasses import dataclass, replace

import numpy as np
import torch

from emiff_core.checkpoint import CheckpointError, load_half_checkpoint
from emiff_core.data.pipeline import decode_image, keep_ratio_size, padded_size, prepare_image
from emiff_core.late_fusion import merge, move_boxes
from emiff_core.model.config import ModelConfig
from emiff_core.model.detections import Detections
from emiff_core.model.vehicle_half import Early, VehicleHalf
from emiff_core.model.views import extrinsic, view_batch
from msg_codec.box_frame import BOX_BYTES, BoxFrame, decode_boxes, is_box_format
from msg_codec.feature_frame import CRC_SIZE, HEADER_SIZE, Limits, decode_frame


class VehicleNodeError(ValueError):
    """Root of the vehicle node's errors."""


class SetupError(VehicleNodeError):
    """A node parameter that cannot work (checkpoint, preset, device); one line, names the parameter."""


class FeatureMismatch(VehicleNodeError):
    """A well-formed feature frame that this model cannot use (shape or padding of another preset)."""


def load_model(checkpoint: str, preset: str, device: str, fast: bool = False,
               warm: bool = False, bf16: bool = False) -> tuple[ModelConfig, VehicleHalf]:
    """Checkpoint ('' = the shipped one) -> (cfg, VehicleHalf in eval mode on device); preset '' = the checkpoint's.
    fast: the exact fast path (emiff_core/model/accelerate.py), bf16: its conv-heavy modules in bf16 (not
    exact); warm: run two dummy frames (vehicle-only and
    fused) so that the first real frame costs what every frame costs (and the fast path's traces are made)."""
    try:
        cfg, model = load_half_checkpoint(VehicleHalf, checkpoint, preset, device)
    except CheckpointError as e:
        raise SetupError(str(e)) from None
    if bf16 and not fast:
        raise SetupError("parameter bf16: needs fast:=true (the bf16 modules are part of the fast path)")
    if fast:
        from emiff_core.model.accelerate import FastOptions, accelerate
        model = accelerate(model, FastOptions(bf16=bf16))
    if warm:
        warm_up(cfg, model)
    return cfg, model


def warm_up(cfg: ModelConfig, model: VehicleHalf) -> None:
    """Two frames of a camera of exactly cfg.image_size looking along +x: vehicle-only, then fused."""
    import cv2
    w, h = cfg.image_size
    jpeg = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()
    K = np.array([[w, 0.0, w / 2], [0.0, w, h / 2], [0.0, 0.0, 1.0]])
    cam_from_lidar = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
    T_world_cam = np.linalg.inv(cam_from_lidar)                       # T_world<-vehicle_lidar = identity
    pad = padded_size(h, w, cfg.pad_divisor)
    feature = InfraFeature(np.zeros((1, *expected_shape(cfg, pad)), np.float32), K, (1.0, 1.0), w, pad,
                           T_world_cam, 0, 0, 0)
    inp = VehicleInput(jpeg, K, T_world_cam, np.eye(4), 0)
    for f in (None, feature) if cfg.use_infra else (None,):
        run_vehicle(cfg, model, inp, f)


@dataclass(frozen=True)
class InfraFeature:
    """A decoded, checked feature frame, ready for the vehicle half."""
    f_T: np.ndarray                 # (1, c, h, w) float32
    K: np.ndarray                   # (3, 3) float64
    scale_wh: tuple[float, float]
    img_w: int                      # resized, unpadded width
    pad_hw: tuple[int, int]
    T_world_cam: np.ndarray         # (4, 4) float64
    stamp_ns: int
    payload_bytes: int              # scales + tensor as stored (what the link carried besides the header)
    frame_bytes: int


@dataclass(frozen=True)
class InfraBoxes:
    """A decoded, checked box frame of the late-fusion wire (`wire:=boxes` at the roadside)."""
    boxes: BoxFrame
    stamp_ns: int
    payload_bytes: int              # the boxes as sent (64 B each)
    frame_bytes: int


def expected_shape(cfg: ModelConfig, pad_hw: tuple[int, int]) -> tuple[int, int, int]:
    """f_T (c, h, w) that InfraHalf gives for a padded input pad_hw (docs/model.md#fc-feature-compressor: c = C/CCR, h = H_pad/4/2^alpha)."""
    c = cfg.fc_channels if cfg.use_fc else cfg.channels
    down = 4 * (2 ** cfg.fc_layers if cfg.use_fc else 1)
    return c, pad_hw[0] // down, pad_hw[1] // down


def decode_feature(data: bytes, cfg: ModelConfig, limits: Limits = Limits()) -> InfraFeature:
    """Frame bytes (untrusted) -> InfraFeature. Raises msg_codec CodecError or FeatureMismatch."""
    fr = decode_frame(data, limits)
    t = fr.tensor.reshape((1,) + fr.tensor.shape[-3:])                 # (1, c, h, w)
    w0, h0 = fr.image_wh
    if w0 < 1 or h0 < 1:
        raise FeatureMismatch(f"feature image_wh {fr.image_wh}: expected a positive image size")
    w, h = keep_ratio_size(w0, h0, tuple(cfg.image_size))
    if w < 1 or h < 1:
        raise FeatureMismatch(f"feature image_wh {fr.image_wh} resizes to {w}x{h}: expected both sides >= 1 pixel")
    pad = padded_size(h, w, cfg.pad_divisor)
    want = expected_shape(cfg, pad)
    if tuple(fr.pad_hw) != pad or t.shape[1:] != want:
        raise FeatureMismatch(f"feature of a {w0}x{h0} image has pad_hw {tuple(fr.pad_hw)} and tensor {t.shape[1:]}; "
                              f"preset {cfg.preset!r} gives pad_hw {pad} and tensor {want} (same preset on both nodes?)")
    return InfraFeature(t, fr.K, tuple(fr.scale_wh), w, pad, fr.T_world_cam, int(fr.stamp_ns),
                        len(data) - HEADER_SIZE - CRC_SIZE, len(data))


def load_verifier(trusted_keys: str, window_ms: float):
    """Parameters trusted_keys ('' = accept unsigned; else comma-separated .pub files) and replay_window_ms."""
    if not trusted_keys.strip():
        return None
    from msg_codec.signing import KeyFileError, Verifier, load_public_keys
    if not window_ms > 0:
        raise SetupError(f"parameter replay_window_ms {window_ms}: expected a positive number of milliseconds")
    try:
        keys = load_public_keys([f.strip() for f in trusted_keys.split(",") if f.strip()])
    except KeyFileError as e:
        raise SetupError(f"parameter trusted_keys: {e}") from None
    return Verifier(keys, int(window_ms * 1e6))


def decode_boxes_frame(data: bytes, cfg: ModelConfig) -> InfraBoxes:
    """Box frame bytes (untrusted) -> InfraBoxes; only a veh_only model merges boxes (late fusion)."""
    if cfg.variant != "veh_only":
        raise FeatureMismatch(f"a box frame (late fusion, wire boxes) came, but this node's checkpoint is variant "
                              f"{cfg.variant!r}: late fusion merges with a veh_only checkpoint's boxes")
    fr = decode_boxes(data)
    return InfraBoxes(fr, int(fr.stamp_ns), BOX_BYTES * len(fr), len(data))


def decode_feature_msg(fmt: str, data: bytes, cfg: ModelConfig, verifier=None) -> InfraFeature | InfraBoxes:
    """A feature message (format, data): signature checked first when `verifier` is set, then decode_feature
    (or decode_boxes_frame for the late-fusion format), then the replay window (a frame is admitted only once
    it decoded). frame_bytes counts the signature."""
    decode = decode_boxes_frame if is_box_format(fmt) else decode_feature
    if verifier is None:
        return decode(data, cfg)
    frame, kid = verifier.verify(data, fmt)
    feature = decode(frame, cfg)
    verifier.admit(kid, feature.stamp_ns)
    return replace(feature, frame_bytes=len(data))


def late_fuse(dets: Detections, infra: InfraBoxes, T_world_vehicle_lidar: np.ndarray) -> Detections:
    """The vehicle's own boxes merged with the roadside's (emiff_core/late_fusion.py), these moved from the
    vehicle frame they were detected in (the pose the roadside used) into this frame's."""
    fr = infra.boxes
    M = np.linalg.inv(np.asarray(T_world_vehicle_lidar, np.float64)) @ fr.T_world_vehicle_lidar
    boxes, scores = merge(dets.boxes, dets.scores, move_boxes(fr.boxes, M), fr.scores)
    return Detections(boxes, scores)


@dataclass(frozen=True)
class VehicleInput:
    """One complete vehicle frame (image, camera_info, camera pose, vehicle pose; equal stamps)."""
    jpeg: bytes
    K: np.ndarray                       # (3, 3) float64
    T_world_camera: np.ndarray          # (4, 4) float64, T_world<-vehicle_camera
    T_world_vehicle_lidar: np.ndarray   # (4, 4) float64
    stamp_ns: int


@dataclass(frozen=True)
class VehicleOutput:
    detections: Detections
    model_ms: float
    timings_ms: dict[str, float]


@dataclass(frozen=True)
class VehicleImage:
    """A vehicle JPEG decoded and prepared for the model, optionally with its f_veh computed ahead."""
    x: torch.Tensor                     # (1, 3, H_pad, W_pad) on the model's device
    scale: tuple[float, float]
    img_w: int
    pad_hw: tuple[int, int]
    f_veh: torch.Tensor | None          # (1, C, H_pad/4, W_pad/4): VehicleHalf.vehicle_feature(x), or None
    timings_ms: dict[str, float]        # decode_ms, prepare_ms[, vehicle_feature_ms]


@torch.no_grad()
def prepare_vehicle_image(cfg: ModelConfig, model: VehicleHalf, jpeg: bytes, with_feature: bool) -> VehicleImage:
    """decode + prepare (+ f_veh when with_feature): what a node can run as soon as the image is there."""
    dev = next(model.parameters()).device
    t0 = time.perf_counter()
    bgr = decode_image(jpeg, "vehicle image")                                       # (H, W, 3) uint8
    td = time.perf_counter()
    x, scale, img_w, pad_hw = prepare_image(bgr, cfg)                               # (1, 3, H_pad, W_pad)
    x = x.to(dev)
    tp = time.perf_counter()
    timings = {"decode_ms": 1e3 * (td - t0), "prepare_ms": 1e3 * (tp - td)}
    f_veh = None
    if with_feature and cfg.use_vehicle:
        f_veh = model.vehicle_feature(x)
        timings["vehicle_feature_ms"] = 1e3 * (time.perf_counter() - tp)
    return VehicleImage(x, scale, img_w, pad_hw, f_veh, timings)


@torch.no_grad()
def infra_scales(cfg: ModelConfig, model: VehicleHalf, feature: InfraFeature) -> tuple[list[torch.Tensor], float]:
    """The feature's infra scales (VehicleHalf.infra_scales), what a node can run as soon as the feature is
    there -> (scales, ms)."""
    dev = next(model.parameters()).device
    t0 = time.perf_counter()
    scales = model.infra_scales(torch.from_numpy(feature.f_T).to(dev))
    return scales, 1e3 * (time.perf_counter() - t0)


@torch.no_grad()
def run_vehicle(cfg: ModelConfig, model: VehicleHalf, inp: VehicleInput, feature: "InfraFeature | InfraBoxes | None",
                image: VehicleImage | None = None, scales: tuple[list[torch.Tensor], float] | None = None
                ) -> VehicleOutput:
    """Detections in vehicle_lidar for one frame; feature None = vehicle-only (VehicleHalf's fallback);
    InfraBoxes (late fusion, a veh_only model) = this frame's own boxes merged with the roadside's.
    image (prepare_vehicle_image of inp.jpeg) and scales (infra_scales of feature): stages computed ahead,
    the same numbers; their times come back in timings_ms (vehicle_feature_ms, infra_scales_ms)."""
    dev = next(model.parameters()).device
    if image is None:
        image = prepare_vehicle_image(cfg, model, inp.jpeg, with_feature=False)
    t0 = time.perf_counter()
    view_v = view_batch(inp.K, extrinsic(inp.T_world_camera, inp.T_world_vehicle_lidar), image.scale,
                        image.img_w, image.pad_hw, dev)
    f_T, view_i = None, None
    timings = dict(image.timings_ms)
    if isinstance(feature, InfraBoxes):
        scales = None
    elif feature is not None and cfg.use_infra:
        f_T = torch.from_numpy(feature.f_T).to(dev)                                      # (1, c, h, w)
        E_i = extrinsic(feature.T_world_cam, inp.T_world_vehicle_lidar)
        view_i = view_batch(feature.K, E_i, feature.scale_wh, feature.img_w, feature.pad_hw, dev)
    else:
        scales = None
    if scales is not None:
        timings["infra_scales_ms"] = scales[1]
    t1 = time.perf_counter()
    early = Early(image.f_veh, scales[0] if scales is not None else None)
    dets = model.predict(image.x, view_v, f_T, view_i, early=early)[0]
    if isinstance(feature, InfraBoxes):                               # late fusion: merge the roadside's boxes
        dets = late_fuse(dets, feature, inp.T_world_vehicle_lidar)
    t2 = time.perf_counter()
    timings["prepare_ms"] += 1e3 * (t1 - t0)
    timings["model_ms"] = 1e3 * (t2 - t1)
    return VehicleOutput(dets, 1e3 * (t2 - t1), timings)
