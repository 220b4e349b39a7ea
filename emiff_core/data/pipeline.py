"""Image and label pipeline: PairSample -> model input, the same for training, offline inference and the nodes.

Follows the official `MultiViewPipeline` (docs/model.md#input-and-schedule):
  LoadImage (BGR -> RGB) -> RandomFlip3D (p 0.5, both views and the GT boxes together) -> Resize (keep ratio;
  training samples the target in 'range' mode, test uses `image_size`) -> Normalize (mmcv mean/std) -> Pad
  (bottom/right, zeros, to `pad_divisor`) -> ObjectRangeFilter (training only).
The vehicle view draws the flip and the resize target; the infrastructure view gets the same ones (docs/model.md#input-and-schedule).
Geometry stays as stored: a flipped view keeps its K and E; the voxel projection un-flips (docs/model.md#voxel-fusion).
"""
from __future__ import annotations

from dataclasses import dataclass

import cv2
import numpy as np
import torch
from torch import Tensor
from torch.utils.data import Dataset

from emiff_core.data.types import PairSample
from emiff_core.errors import EmiffCoreError
from emiff_core.geometry.boxes import wrap_angle
from emiff_core.model.config import ModelConfig
from emiff_core.model.views import ViewBatch

# mmcv Normalize of the official config (docs/model.md#input-and-schedule), applied after BGR -> RGB
MEAN_RGB = np.array([123.675, 116.28, 103.53], dtype=np.float32)
STD_RGB = np.array([58.395, 57.12, 57.375], dtype=np.float32)
_MEAN_RGB_3, _STD_RGB_3 = MEAN_RGB.reshape(3, 1, 1), STD_RGB.reshape(3, 1, 1)
# ObjectRangeFilter of the training pipeline: BEV (x0, y0, x1, y1), centre strictly inside (docs/model.md#input-and-schedule)
TRAIN_BEV_RANGE = (0.0, -39.68, 92.16, 39.68)
FLIP_RATIO = 0.5
MAX_REDRAWS = 1000  # filter_empty_gt: give up with an error rather than loop forever on an all-empty set


class ImageError(EmiffCoreError):
    """An image that cannot be decoded or has the wrong layout."""


def decode_image(src: bytes | np.ndarray, name: str = "image") -> np.ndarray:
    """JPEG/PNG bytes or a (H, W, 3) uint8 BGR array -> (H, W, 3) uint8 BGR."""
    if isinstance(src, (bytes, bytearray, memoryview)):
        img = cv2.imdecode(np.frombuffer(src, dtype=np.uint8), cv2.IMREAD_COLOR)
        if img is None:
            raise ImageError(f"{name}: {len(src)} bytes do not decode as an image (expected JPEG)")
        return img
    img = np.asarray(src)
    if img.ndim != 3 or img.shape[2] != 3 or img.dtype != np.uint8:
        raise ImageError(f"{name}: got array {img.dtype} {img.shape}, expected uint8 (H, W, 3) BGR")
    return img


def load_image(path) -> np.ndarray:
    img = cv2.imread(str(path), cv2.IMREAD_COLOR)
    if img is None:
        raise ImageError(f"{path}: cannot read image (missing or not a JPEG)")
    return img


def keep_ratio_size(w: int, h: int, target: tuple[int, int]) -> tuple[int, int]:
    """mmcv `rescale_size` with keep_ratio: fit the long edge to max(target) and the short to min(target)."""
    long_t, short_t = max(target), min(target)
    s = min(long_t / max(h, w), short_t / min(h, w))
    return int(w * s + 0.5), int(h * s + 0.5)


def sample_train_target(rng: np.random.Generator, scales) -> tuple[int, int]:
    """Resize 'range' mode: long edge ~U{long_lo..long_hi}, short edge ~U{short_lo..short_hi} (docs/model.md#input-and-schedule)."""
    longs = [max(s) for s in scales]
    shorts = [min(s) for s in scales]
    return int(rng.integers(min(longs), max(longs) + 1)), int(rng.integers(min(shorts), max(shorts) + 1))


def _resize(bgr: np.ndarray, target: tuple[int, int], flip: bool) -> tuple[np.ndarray, tuple[float, float]]:
    """(H, W, 3) BGR -> (h, w, 3) BGR flipped (optional) and resized keeping the ratio, (sw, sh)."""
    h0, w0 = bgr.shape[:2]
    if flip:  # the official order flips before the resize (docs/model.md#input-and-schedule)
        bgr = cv2.flip(bgr, 1)
    w, h = keep_ratio_size(w0, h0, target)
    if w < 1 or h < 1:  # a 1x3000 image would resize to width 0 and cv2.resize would raise
        raise ImageError(f"image {w0}x{h0} resizes to {w}x{h} at target {tuple(target)}: "
                         f"expected an aspect ratio that keeps both sides at least 1 pixel")
    return cv2.resize(bgr, (w, h), interpolation=cv2.INTER_LINEAR), (w / w0, h / h0)  # mmcv 'bilinear'


def normalize_into(dst: np.ndarray, bgr: np.ndarray) -> None:
    """(h, w, 3) uint8 BGR -> dst (3, h, w) float32 view: RGB, (x - mean) / std (mmcv Normalize), in place.

    Float32 subtract then divide, as `(rgb.astype(float32) - MEAN_RGB) / STD_RGB` does, so the values are the
    same bits; two numpy passes into the caller's (padded) buffer instead of four temporaries, on one thread
    (a torch op here would wake torch's thread pool and wait on it: bench/bench_nodes.py).
    """
    np.subtract(bgr.transpose(2, 0, 1)[::-1], _MEAN_RGB_3, out=dst)   # (3, h, w) RGB view of the uint8 image
    np.divide(dst, _STD_RGB_3, out=dst)


def resize_normalize(bgr: np.ndarray, target: tuple[int, int], flip: bool) -> tuple[Tensor, tuple[float, float], int]:
    """(H, W, 3) BGR -> (3, h, w) float32 normalised RGB, (sw, sh), resized width w (unpadded)."""
    img, scale = _resize(bgr, target, flip)
    out = np.empty((3, img.shape[0], img.shape[1]), dtype=np.float32)
    normalize_into(out, img)
    return torch.from_numpy(out), scale, img.shape[1]


def padded_size(h: int, w: int, divisor: int) -> tuple[int, int]:
    return -(-h // divisor) * divisor, -(-w // divisor) * divisor


def pad_stack(imgs: list[Tensor], divisor: int) -> Tensor:
    """Pad each (3, h, w) bottom/right with zeros to the batch's largest size rounded up to divisor -> (B, 3, H, W)."""
    H = max(i.shape[1] for i in imgs)
    W = max(i.shape[2] for i in imgs)
    H, W = padded_size(H, W, divisor)
    out = imgs[0].new_zeros((len(imgs), 3, H, W))
    for b, img in enumerate(imgs):
        out[b, :, : img.shape[1], : img.shape[2]] = img
    return out


def prepare_image(src: bytes | np.ndarray, cfg: ModelConfig):
    """Test-time preprocessing of one image, shared by offline inference and the nodes.

    src: JPEG bytes or a BGR array. Returns (Tensor[1, 3, H_pad, W_pad], (sw, sh), img_w, (H_pad, W_pad)).
    Same values as resize_normalize + pad_stack, normalised straight into the zero-padded buffer.
    """
    img, scale = _resize(decode_image(src), tuple(cfg.image_size), flip=False)
    h, w = img.shape[:2]
    H, W = padded_size(h, w, cfg.pad_divisor)
    x = np.zeros((1, 3, H, W), dtype=np.float32)   # (1, 3, H_pad, W_pad), bottom/right zeros
    normalize_into(x[0, :, :h, :w], img)
    return torch.from_numpy(x), scale, w, (H, W)


def flip_boxes(boxes: np.ndarray) -> np.ndarray:
    """Mirror (N, 7) boxes across the x-z plane of vehicle_lidar: y -> -y, yaw -> -yaw (docs/model.md#input-and-schedule)."""
    out = np.array(boxes, dtype=np.float64, copy=True).reshape(-1, 7)
    out[:, 1] = -out[:, 1]
    out[:, 6] = -out[:, 6]
    return out


def range_filter(boxes: np.ndarray, bev_range=TRAIN_BEV_RANGE) -> np.ndarray:
    """Keep boxes whose BEV centre is strictly inside (x0, y0, x1, y1); yaw wrapped to [-pi, pi) (docs/model.md#input-and-schedule)."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    x0, y0, x1, y1 = bev_range
    keep = (boxes[:, 0] > x0) & (boxes[:, 1] > y0) & (boxes[:, 0] < x1) & (boxes[:, 1] < y1)
    out = boxes[keep].copy()
    out[:, 6] = wrap_angle(out[:, 6])
    return out


@dataclass
class FrameSample:
    """One pair after the pipeline (unpadded images)."""
    vehicle_id: str
    veh_img: Tensor                 # (3, h_v, w_v)
    inf_img: Tensor                 # (3, h_i, w_i)
    veh_scale: tuple[float, float]  # (sw, sh)
    inf_scale: tuple[float, float]
    flip: bool
    K_v: np.ndarray                 # (3, 3)
    K_i: np.ndarray
    E_v: np.ndarray                 # (4, 4) vehicle_lidar -> vehicle camera
    E_i: np.ndarray                 # (4, 4) vehicle_lidar -> infrastructure camera
    gt_boxes: np.ndarray            # (N, 7), flipped with the images


def apply_pipeline(pair: PairSample, cfg: ModelConfig, flip: bool, target: tuple[int, int],
                   filter_gt: bool) -> FrameSample:
    """Load both images, flip (both views and the GT together), resize to `target` keeping the ratio,
    normalise; filter_gt: the training ObjectRangeFilter (docs/model.md#input-and-schedule)."""
    veh, inf = load_image(pair.vehicle_image), load_image(pair.infra_image)
    gt = np.asarray(pair.gt_boxes, dtype=np.float64).reshape(-1, 7)
    gt = flip_boxes(gt) if flip else gt
    gt = range_filter(gt) if filter_gt else gt
    veh_img, veh_scale, _ = resize_normalize(veh, target, flip)
    inf_img, inf_scale, _ = resize_normalize(inf, target, flip)  # same flip and target as the vehicle (docs/model.md#input-and-schedule)
    return FrameSample(pair.vehicle_id, veh_img, inf_img, veh_scale, inf_scale, flip,
                       np.asarray(pair.vehicle_cam.K), np.asarray(pair.infra_cam.K), pair.E_v, pair.E_i, gt)


def process_pair(pair: PairSample, cfg: ModelConfig, rng: np.random.Generator | None) -> FrameSample:
    """rng None: the test pipeline (image_size, no flip, no GT filter). Else the training one (docs/model.md#input-and-schedule)."""
    if rng is None:
        return apply_pipeline(pair, cfg, False, tuple(cfg.image_size), filter_gt=False)
    flip = bool(rng.random() < FLIP_RATIO)
    target = sample_train_target(rng, cfg.train_scales)
    return apply_pipeline(pair, cfg, flip, target, filter_gt=True)


@dataclass
class Batch:
    """A collated batch of B pairs: the model's input plus the targets."""
    vehicle_ids: list[str]
    veh_img: Tensor                 # (B, 3, H_pad, W_pad)
    inf_img: Tensor | None          # (B, 3, H_pad_i, W_pad_i); None: no infrastructure image
    veh: ViewBatch
    inf: ViewBatch
    gt_boxes: list[Tensor]          # B x (N_b, 7) float32

    def to(self, device) -> "Batch":
        inf_img = None if self.inf_img is None else self.inf_img.to(device)  # None: vehicle-only run
        return Batch(self.vehicle_ids, self.veh_img.to(device), inf_img, self.veh.to(device),
                     self.inf.to(device), [g.to(device) for g in self.gt_boxes])


def _view_batch(samples: list[FrameSample], side: str, imgs: Tensor) -> ViewBatch:
    """side 'veh' or 'inf'; imgs (B, 3, H_pad, W_pad) the padded images of that side."""
    k, e = ("K_v", "E_v") if side == "veh" else ("K_i", "E_i")
    K = torch.tensor(np.stack([getattr(s, k) for s in samples]), dtype=torch.float32)                # (B, 3, 3)
    E = torch.tensor(np.stack([getattr(s, e) for s in samples]), dtype=torch.float32)                # (B, 4, 4)
    scale = torch.tensor([getattr(s, f"{side}_scale") for s in samples], dtype=torch.float32)        # (B, 2)
    img_w = torch.tensor([getattr(s, f"{side}_img").shape[2] for s in samples], dtype=torch.float32)  # (B,)
    flip = torch.tensor([s.flip for s in samples], dtype=torch.bool)                                 # (B,)
    return ViewBatch(K=K, E=E, scale=scale, flip=flip, img_w=img_w, pad_hw=(imgs.shape[2], imgs.shape[3]))


def make_collate(pad_divisor: int):
    """A DataLoader collate_fn: pads each side to the batch's largest image (multiple of pad_divisor)."""
    def collate(samples: list[FrameSample]) -> Batch:
        veh_img = pad_stack([s.veh_img for s in samples], pad_divisor)
        inf_img = pad_stack([s.inf_img for s in samples], pad_divisor)
        return Batch([s.vehicle_id for s in samples], veh_img, inf_img, _view_batch(samples, "veh", veh_img),
                     _view_batch(samples, "inf", inf_img),
                     [torch.tensor(s.gt_boxes, dtype=torch.float32).reshape(-1, 7) for s in samples])
    return collate


class PairDataset(Dataset):
    """Pairs through the pipeline; `repeat` is the official RepeatDataset (one epoch = repeat passes, docs/model.md#input-and-schedule).

    Training randomness (flip, scale, filter_empty_gt redraws) comes from a generator keyed by
    (seed, epoch, index), so it does not depend on worker count, rank or where a run was resumed.
    """

    def __init__(self, pairs: list[PairSample], cfg: ModelConfig, train: bool, seed: int = 0, repeat: int = 1):
        if not pairs:
            raise ValueError("PairDataset: no pairs (check the split and the split file)")
        self.pairs, self.cfg, self.train, self.seed, self.repeat = list(pairs), cfg, train, seed, repeat
        self.epoch = 0

    def set_epoch(self, epoch: int) -> None:
        self.epoch = epoch

    def __len__(self) -> int:
        return len(self.pairs) * self.repeat

    def __getitem__(self, index: int) -> FrameSample:
        i = index % len(self.pairs)
        if not self.train:
            return process_pair(self.pairs[i], self.cfg, None)
        rng = np.random.default_rng([self.seed, self.epoch, index])
        for _ in range(MAX_REDRAWS):
            s = process_pair(self.pairs[i], self.cfg, rng)
            if len(s.gt_boxes):
                return s
            i = int(rng.integers(len(self.pairs)))  # filter_empty_gt: redraw another sample at random (docs/model.md#input-and-schedule)
        raise ValueError(f"PairDataset: {MAX_REDRAWS} draws in a row had no GT box inside {TRAIN_BEV_RANGE}; "
                         "the training split needs frames with cars in range")
