"""What the model knows about each camera view of a batch: the typed hand-off between the data
pipeline, the voxel projection (voxel.py) and CCM (ccm.py).

All geometry is relative to `vehicle_lidar`, so the tensors stay small (tens of metres) and float32 is
enough here; world poses (thousands of metres) are composed in float64 numpy before this point.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor


@dataclass
class ViewBatch:
    """One side (vehicle or infrastructure) of a batch of B frames.

    K       (B, 3, 3)  intrinsics of the image as stored (before resize), float32
    E       (B, 4, 4)  vehicle_lidar -> this camera, float32
    scale   (B, 2)     (sw, sh) resize factors applied to the stored image
    flip    (B,)       bool: the resized image was flipped horizontally (training augmentation, docs/model.md#input-and-schedule);
                       the GT boxes of a flipped frame are mirrored (y -> -y, yaw -> -yaw)
    img_w   (B,)       resized, unpadded image width in pixels (flip maps u -> img_w - u, docs/model.md#voxel-fusion)
    pad_hw  (H_pad, W_pad) padded batch image size: the grid_sample normaliser (docs/model.md#voxel-fusion step 4)
    """
    K: Tensor
    E: Tensor
    scale: Tensor
    flip: Tensor
    img_w: Tensor
    pad_hw: tuple[int, int]

    def to(self, device: torch.device | str) -> "ViewBatch":
        return ViewBatch(self.K.to(device), self.E.to(device), self.scale.to(device), self.flip.to(device),
                         self.img_w.to(device), self.pad_hw)

    def __getitem__(self, idx) -> "ViewBatch":
        """Select frames of the batch (idx: slice, index tensor or bool mask)."""
        return ViewBatch(self.K[idx], self.E[idx], self.scale[idx], self.flip[idx], self.img_w[idx], self.pad_hw)

    @property
    def batch_size(self) -> int:
        return self.K.shape[0]


def extrinsic(T_world_cam: np.ndarray, T_world_vehicle_lidar: np.ndarray) -> np.ndarray:
    """(4, 4) float64 vehicle_lidar -> camera: inv(T_world_cam) · T_world_vehicle_lidar."""
    return np.linalg.inv(np.asarray(T_world_cam, np.float64)) @ np.asarray(T_world_vehicle_lidar, np.float64)


def view_batch(K: np.ndarray, E: np.ndarray, scale_wh, img_w: int, pad_hw, device) -> ViewBatch:
    """One camera of one frame as the model's ViewBatch (B = 1, no flip at test time)."""
    return ViewBatch(K=torch.tensor(np.asarray(K)[None], dtype=torch.float32),              # (1, 3, 3)
                     E=torch.tensor(np.asarray(E)[None], dtype=torch.float32),              # (1, 4, 4)
                     scale=torch.tensor([list(scale_wh)], dtype=torch.float32),             # (1, 2)
                     flip=torch.zeros(1, dtype=torch.bool), img_w=torch.tensor([float(img_w)]),
                     pad_hw=(int(pad_hw[0]), int(pad_hw[1]))).to(device)
