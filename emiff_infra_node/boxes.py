"""`wire:=boxes`, late fusion at the roadside: the inf_only detector's boxes instead of a feature.

Our inf_only detector is the infrastructure half (backbone, FPN, FC encoder) followed by the vehicle half's
voxel fusion, 3D neck and head on the vehicle's voxel grid (docs/experiments.md#late-fusion). The grid lies in
`vehicle_lidar`, so the roadside needs the vehicle's pose: it subscribes to the vehicle pose topic (V2X
vehicles broadcast their position) and, for each roadside image, takes the pose sample nearest the image
stamp (choose_pose). The boxes go out with that pose (msg_codec/box_frame.py); the vehicle moves them into its
own frame, which is the identity when the pose is its own (lock-step replay of VIC-Sync pairs), so the online
boxes are then the offline `emiff eval --late-fusion` ones.
"""
from __future__ import annotations

import time
from dataclasses import dataclass
from typing import Sequence

import numpy as np
import torch

from emiff_core.checkpoint import CheckpointError, load_half_checkpoint
from emiff_core.data.pipeline import decode_image, prepare_image
from emiff_core.model.config import ModelConfig
from emiff_core.model.infra_half import InfraHalf
from emiff_core.model.vehicle_half import VehicleHalf
from emiff_core.model.views import extrinsic, view_batch
from emiff_infra_node.core import InfraInput, SetupError
from msg_codec.box_frame import CRC_SIZE, HEADER_SIZE, BoxFrame, encode_boxes


@dataclass(frozen=True)
class PoseDecision:
    action: str                                  # "run", "wait" or "skip"
    pose: tuple[int, np.ndarray] | None = None   # (stamp_ns, T_world<-vehicle_lidar) when "run"
    reason: str = ""                             # why "skip"


def choose_pose(poses: Sequence[tuple[int, np.ndarray]], stamp_ns: int, waited_ns: int, wait_ns: int,
                max_age_ns: int) -> PoseDecision:
    """The vehicle pose sample for a roadside image at stamp_ns. poses: (stamp, T) oldest first.
    The nearest sample, once it is known to be the nearest: a sample at or after the stamp has arrived, or
    the newest one is closer to the stamp than half the last gap between samples (at a steady rate the next
    one is further; a gap above max_age_ns, e.g. across a pause of the stream, says nothing of the rate), or
    the image has waited wait_ns. A nearest sample further than max_age_ns: skip."""
    if not poses:
        return PoseDecision("skip", reason="no vehicle pose received yet") if waited_ns >= wait_ns else PoseDecision("wait")
    after = [p for p in poses if p[0] >= stamp_ns]
    before = [p for p in poses if p[0] < stamp_ns]
    decided = bool(after) or waited_ns >= wait_ns
    if not decided and len(poses) >= 2:
        gap = poses[-1][0] - poses[-2][0]        # the pose rate, if the last two samples are of one stream
        decided = gap <= max_age_ns and 2 * (stamp_ns - poses[-1][0]) <= gap
    if not decided:
        return PoseDecision("wait")
    cands = ([before[-1]] if before else []) + ([after[0]] if after else [])
    best = min(cands, key=lambda p: (abs(p[0] - stamp_ns), p[0]))
    if abs(best[0] - stamp_ns) > max_age_ns:
        return PoseDecision("skip", reason=f"the nearest vehicle pose is {abs(best[0] - stamp_ns) / 1e6:.0f} ms "
                                           f"from the image (max_pose_age_ms {max_age_ns / 1e6:.0f})")
    return PoseDecision("run", best)


@dataclass
class Detector:
    """The inf_only detector at the roadside: both halves of one checkpoint."""
    cfg: ModelConfig
    infra: InfraHalf
    head: VehicleHalf


def load_detector(checkpoint: str, preset: str, device: str, fast: bool = False, warm: bool = False) -> Detector:
    """An inf_only checkpoint -> Detector (eval mode, the exact fast path when asked); SetupError otherwise."""
    try:
        cfg, infra = load_half_checkpoint(InfraHalf, checkpoint, preset, device)
        _, head = load_half_checkpoint(VehicleHalf, checkpoint, preset, device)
    except CheckpointError as e:
        raise SetupError(str(e)) from None
    if cfg.variant != "inf_only":
        raise SetupError(f"parameter wire boxes: late fusion sends the inf_only detector's boxes; checkpoint "
                         f"{checkpoint or '(shipped)'} is variant {cfg.variant!r} (train one with --variant inf_only)")
    if fast:
        from emiff_core.model.accelerate import FastOptions, accelerate
        infra, head = accelerate(infra, FastOptions()), accelerate(head, FastOptions())
    det = Detector(cfg, infra, head)
    if warm:
        import cv2
        w, h = cfg.image_size
        jpeg = cv2.imencode(".jpg", np.zeros((h, w, 3), np.uint8))[1].tobytes()
        K = np.array([[w, 0.0, w / 2], [0.0, w, h / 2], [0.0, 0.0, 1.0]])
        cam_from_lidar = np.array([[0.0, -1, 0, 0], [0, 0, -1, 0], [1, 0, 0, 0], [0, 0, 0, 1]])
        run_boxes(det, InfraInput(jpeg, K, (w, h), np.linalg.inv(cam_from_lidar), 0), 0, np.eye(4), 0)
    return det


@dataclass(frozen=True)
class BoxesOutput:
    frame: bytes
    payload_bytes: int          # the boxes as stored (64 B each), as InfraOutput's tensor
    model_ms: float
    timings_ms: dict[str, float]


@torch.no_grad()
def run_boxes(det: Detector, inp: InfraInput, pose_stamp_ns: int, T_world_vehicle_lidar: np.ndarray,
              seq: int) -> BoxesOutput:
    """One roadside frame: image -> f_T -> boxes on the vehicle's grid at the given pose -> box frame bytes."""
    dev = next(det.infra.parameters()).device
    t0 = time.perf_counter()
    bgr = decode_image(inp.jpeg, "infrastructure image")                # (H, W, 3) uint8
    td = time.perf_counter()
    x, scale, img_w, pad_hw = prepare_image(bgr, det.cfg)               # (1, 3, H_pad, W_pad)
    view_i = view_batch(inp.K, extrinsic(inp.T_world_cam, T_world_vehicle_lidar), scale, img_w, pad_hw, dev)
    t1 = time.perf_counter()
    f_T = det.infra(x.to(dev))                                           # (1, c, h, w)
    dets = det.head.predict(None, None, f_T, view_i)[0]
    t2 = time.perf_counter()
    data = encode_boxes(BoxFrame(dets.boxes, dets.scores, np.asarray(T_world_vehicle_lidar, np.float64),
                                 int(inp.stamp_ns), int(pose_stamp_ns), int(seq)))
    t3 = time.perf_counter()
    ms = {"decode_ms": 1e3 * (td - t0), "prepare_ms": 1e3 * (t1 - td), "model_ms": 1e3 * (t2 - t1),
          "encode_ms": 1e3 * (t3 - t2)}
    return BoxesOutput(data, len(data) - HEADER_SIZE - CRC_SIZE, ms["model_ms"], ms)
