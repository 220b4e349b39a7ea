"""Point-sampling voxel fusion (docs/model.md#voxel-fusion).

Every voxel centre of a fixed grid in `vehicle_lidar` is projected into each camera with K·E, the
image feature at that pixel is fetched (nearest, zeros outside), and the per-view volumes are averaged.

Quirks of the official code kept on purpose (docs/model.md#voxel-fusion, docs/model.md#quirks-kept-on-purpose):
  * x has n_voxels[0] bins over [x0, x1], y n_voxels[1] over [y0, y1], z n_voxels[2] over [z0, z1]
    (the paper's 248 x 288 x 12, "swapped" versus the nominal voxel size, but self-consistent);
  * pixel coordinates are normalised by the PADDED image size, not the feature map size, and
    grid_sample runs with align_corners=True;
  * voxels behind a camera are sampled too (negative depth is not masked in sampling).
The `mask` returned next to each volume (in the image and in front of the camera) is only used by the
optional mask-aware fusion (ModelConfig.mask_aware_fusion); the paper's fusion is a plain mean.
"""
from __future__ import annotations

import torch
import torch.nn.functional as F
from torch import Tensor

from emiff_core.device import full_precision
from emiff_core.model.config import ModelConfig
from emiff_core.model.views import ViewBatch

# |depth| below this is treated as this (sign kept): exactly-zero depth would give inf/NaN pixels,
# which grid_sample does not define; the official code never hits it with real calibrations.
_MIN_ABS_DEPTH = 1e-5


def bin_midpoints(lo: float, hi: float, n: int, device, dtype) -> Tensor:
    """n bin midpoints over [lo, hi] (AlignedAnchor3DRangeGenerator with align_corner=False)."""
    step = (hi - lo) / n
    return lo + (torch.arange(n, device=device, dtype=dtype) + 0.5) * step


def voxel_centers(cfg: ModelConfig, device: torch.device | str | None = None,
                  dtype: torch.dtype = torch.float32) -> Tensor:
    """Voxel centres in vehicle_lidar, (N, 3) with N = X*Y*Z, ordered z-major, then y, then x (docs/model.md#voxel-fusion).

    Index of voxel (ix, iy, iz) is (iz * Y + iy) * X + ix.
    """
    x0, y0, z0, x1, y1, z1 = cfg.point_cloud_range
    X, Y, Z = cfg.n_voxels
    xs = bin_midpoints(x0, x1, X, device, dtype)
    ys = bin_midpoints(y0, y1, Y, device, dtype)
    zs = bin_midpoints(z0, z1, Z, device, dtype)
    zz, yy, xx = torch.meshgrid(zs, ys, xs, indexing="ij")          # each (Z, Y, X)
    return torch.stack([xx, yy, zz], dim=-1).reshape(-1, 3)          # (N, 3)


def _check_view(feat: Tensor, view: ViewBatch) -> None:
    if feat.dim() != 4:
        raise ValueError(f"sample_view: feat must be (B, C, h, w), got shape {tuple(feat.shape)}")
    B = feat.shape[0]
    shapes = {"K": (B, 3, 3), "E": (B, 4, 4), "scale": (B, 2), "flip": (B,), "img_w": (B,)}
    for name, want in shapes.items():
        got = tuple(getattr(view, name).shape)
        if got != want:
            raise ValueError(f"sample_view: ViewBatch.{name} has shape {got}, expected {want} for batch {B}")
    H_pad, W_pad = view.pad_hw
    if H_pad <= 0 or W_pad <= 0:
        raise ValueError(f"sample_view: ViewBatch.pad_hw {view.pad_hw} must be positive")


def project_centers(points: Tensor, view: ViewBatch) -> tuple[Tensor, Tensor, Tensor]:
    """Vehicle-lidar points (N, 3) -> pixel (u, v) in the resized, possibly flipped image, and depth.

    Returns u (B, N), v (B, N), depth (B, N), following docs/model.md#voxel-fusion steps 1-3.
    """
    B = view.K.shape[0]
    dtype = points.dtype
    # step 1: a flipped sample's boxes were mirrored (y -> -y); un-mirror the points before projecting
    sign_y = 1.0 - 2.0 * view.flip.to(dtype)                         # (B,): -1 where flipped
    pts = points.unsqueeze(0).expand(B, -1, -1)                      # (B, N, 3)
    pts = torch.stack([pts[..., 0], pts[..., 1] * sign_y[:, None], pts[..., 2]], dim=-1)
    # step 2: (K4 @ E) [p; 1]; K4 has K in [:3, :3] and a zero 4th column, so its first 3 rows are K @ E[:3]
    P = view.K.to(dtype) @ view.E.to(dtype)[:, :3, :]               # (B, 3, 4)
    cam = pts @ P[:, :, :3].transpose(1, 2) + P[:, None, :, 3]       # (B, N, 3)
    depth = cam[..., 2]
    safe = torch.where(depth.abs() < _MIN_ABS_DEPTH,
                       torch.where(depth < 0, -_MIN_ABS_DEPTH, _MIN_ABS_DEPTH), depth)
    # step 3: resize, then mirror u in the resized, unpadded image
    sw, sh = view.scale[:, 0:1].to(dtype), view.scale[:, 1:2].to(dtype)
    u = cam[..., 0] / safe * sw                                      # (B, N)
    v = cam[..., 1] / safe * sh
    img_w = view.img_w.to(dtype)[:, None]
    u = torch.where(view.flip[:, None].bool(), img_w - u, u)
    return u, v, depth


def sampling_grid(view: ViewBatch, cfg: ModelConfig, dtype: torch.dtype = torch.float32) -> tuple[Tensor, Tensor]:
    """Every voxel centre's grid_sample coordinate in this view, (B, 1, N, 2) in [-1, 1] for the padded image
    (normalised by the padded size), and its depth (B, N). Always in `dtype` (float32 or float64), autocast off: in bf16 the
    projection would put pixels several px off."""
    with full_precision(view.K.device):
        H_pad, W_pad = view.pad_hw
        points = voxel_centers(cfg, device=view.K.device, dtype=dtype)       # (N, 3)
        u, v, depth = project_centers(points, view)                          # (B, N) each
        grid = torch.stack([u / W_pad * 2 - 1, v / H_pad * 2 - 1], dim=-1).unsqueeze(1)
        return grid.to(dtype), depth


def nearest_pixels(grid: Tensor, h: int, w: int) -> Tensor:
    """The pixel that grid_sample(mode='nearest', padding_mode='zeros', align_corners=True) reads at each
    grid point: (B, 1, N, 2) -> (B, N) int64 flat index y*w + x into an (h, w) map, -1 where it reads the zero
    padding. Found by grid_sample itself on an image of pixel numbers (exact in the grid's float dtype for
    any map under 2^24 pixels), so it agrees with grid_sample's own rounding bit for bit."""
    B = grid.shape[0]
    if h * w >= 2 ** 24:
        raise ValueError(f"nearest_pixels: a {h}x{w} map has too many pixels to number exactly")
    numbers = torch.arange(1, h * w + 1, device=grid.device, dtype=grid.dtype).view(1, 1, h, w)
    got = F.grid_sample(numbers.expand(B, 1, h, w), grid, mode="nearest", padding_mode="zeros",
                        align_corners=True)                                   # (B, 1, 1, N): number or 0
    return got.view(B, -1).long() - 1


def gather_volume(feat: Tensor, pixels: Tensor, cfg: ModelConfig) -> Tensor:
    """feat (B, C, h, w) at the voxels' pixels (B, N) from nearest_pixels (N in z, y, x order, -1 = zero)
    -> (B, C, X, Y, Z), contiguous: the values grid_sample fetches, gathered straight into the volume's order
    (index h*w is an appended zero pixel, so a voxel reading zero costs no extra pass over the volume)."""
    B, C, h, w = feat.shape
    X, Y, Z = cfg.n_voxels
    px = pixels.view(B, Z, Y, X).permute(0, 3, 2, 1).reshape(B, 1, X * Y * Z)   # voxel order (x, y, z)
    px = torch.where(px >= 0, px, h * w)
    flat = torch.cat([feat.reshape(B, C, h * w), feat.new_zeros(B, C, 1)], dim=2)   # (B, C, h*w + 1)
    return torch.gather(flat, 2, px.expand(B, C, -1)).view(B, C, X, Y, Z)


def _xyz(t: Tensor, cfg: ModelConfig) -> Tensor:
    """(B, N) in (z, y, x) voxel order -> (B, 1, X, Y, Z), contiguous."""
    X, Y, Z = cfg.n_voxels
    return t.reshape(t.shape[0], 1, Z, Y, X).permute(0, 1, 4, 3, 2).contiguous()


def sample_view(feat: Tensor, view: ViewBatch, cfg: ModelConfig) -> tuple[Tensor, Tensor]:
    """Sample one side's image features at every voxel centre (docs/model.md#voxel-fusion).

    feat (Tensor[B, C, h, w]): the side's stride-4 feature map of the padded image.
    Returns vol (Tensor[B, C, X, Y, Z], contiguous) and mask (Tensor[B, 1, X, Y, Z], feat's dtype, 1 where the
    voxel lands inside the padded image, as grid_sample sees it, and in front of the camera).
    The values are grid_sample's (nearest, zeros outside, align_corners=True), gathered by the pixel index
    grid_sample picks (nearest_pixels): the same numbers, without grid_sample's C-channel pass and the
    permutation into (X, Y, Z) afterwards.
    """
    _check_view(feat, view)
    B, C, h, w = feat.shape
    X, Y, Z = cfg.n_voxels
    # pixel coordinates stay at least float32 whatever the features' dtype or an enclosing autocast
    sdtype = torch.float64 if feat.dtype == torch.float64 else torch.float32
    with full_precision(feat.device):
        grid, depth = sampling_grid(view.to(feat.device), cfg, sdtype)     # (B, 1, N, 2), (B, N)
        pixels = nearest_pixels(grid, h, w)                                  # (B, N), -1 outside
    vol = gather_volume(feat, pixels, cfg)                                   # (B, C, X, Y, Z)
    inside = (pixels >= 0) & (depth > 0)                                     # (B, N) in (z, y, x) order
    return vol, _xyz(inside.to(feat.dtype), cfg)


def sample_masked_mean(feats: list[Tensor], views: list[ViewBatch], cfg: ModelConfig,
                       keep: Tensor | None = None) -> Tensor:
    """Mask-aware fusion of one or more views: sum(vol * mask) / max(sum(mask), 1) over the views, the
    numbers of sample_view + fuse_volumes(mask_aware=True) (a zero may come out as +0 where those give -0),
    in three passes over the volume instead of a dozen: a voxel outside a view's mask gathers the zero pixel.

    feats: per view (B, C, h, w); keep (B,) bool: False removes the last view of that frame (a missing or
    dropped infrastructure view), None = all kept. Returns (B, C, X, Y, Z), contiguous.
    """
    vols, count = [], None
    for k, (f, v) in enumerate(zip(feats, views)):
        _check_view(f, v)
        sdtype = torch.float64 if f.dtype == torch.float64 else torch.float32
        with full_precision(f.device):
            grid, depth = sampling_grid(v.to(f.device), cfg, sdtype)            # (B, 1, N, 2), (B, N)
            seen = (nearest_pixels(grid, *f.shape[2:]) + 1) * (depth > 0)       # pixel + 1, 0 = unseen
        if keep is not None and k == len(feats) - 1:
            seen = seen * keep.to(seen.device, torch.bool)[:, None]
        vols.append(gather_volume(f, seen - 1, cfg))                           # (B, C, X, Y, Z), 0 unseen
        count = (seen > 0).to(f.dtype) if count is None else count + (seen > 0).to(f.dtype)
    out = vols[0]
    for vol in vols[1:]:
        out += vol
    return out.div_(_xyz(count.clamp(min=1), cfg))


def sample_mean(feats: list[Tensor], views: list[ViewBatch], cfg: ModelConfig, n_views: int,
                keep: Tensor | None = None) -> Tensor:
    """The paper's fusion of several views at once: sample_view of each, summed and divided by n_views, as
    fuse_volumes(mask_aware=False) does, with the same values bit for bit, but without masks.

    feats: per view (B, C, h, w), all the same shape; keep (B,) float: multiplies the last view (a missing
    infrastructure view: 0), None = all kept. Returns (B, C, X, Y, Z), contiguous.
    """
    h, w = feats[0].shape[2:]
    for f, v in zip(feats, views):
        _check_view(f, v)
    sdtype = torch.float64 if feats[0].dtype == torch.float64 else torch.float32
    with full_precision(feats[0].device):
        pixels = [nearest_pixels(sampling_grid(v.to(f.device), cfg, sdtype)[0], h, w) for f, v in zip(feats, views)]
    vols = [gather_volume(f, px, cfg) for f, px in zip(feats, pixels)]         # each (B, C, X, Y, Z)
    if keep is not None:
        vols[-1] = vols[-1] * keep.to(vols[-1].dtype)[:, None, None, None, None]
    out = vols[0].clone()
    for vol in vols[1:]:
        out += vol
    return out.div_(n_views)


def fuse_volumes(vols: list[Tensor], masks: list[Tensor], mask_aware: bool,
                 n_views: int | None = None) -> Tensor:
    """Fuse the per-view volumes (each Tensor[B, C, X, Y, Z]) into one (B, C, X, Y, Z).

    Paper (mask_aware=False, docs/model.md#voxel-fusion): plain mean sum(vols) / n_views, n_views defaulting to len(vols). Pass
    n_views=2 with only the vehicle volume to keep the paper's scaling when the infrastructure view is
    missing (a voxel only the vehicle sees is then halved, as it always was in training).
    mask_aware=True: sum(vol * mask) / max(sum(mask), 1), i.e. the mean over the views that see the voxel;
    a missing view is absent from the lists or has mask 0.
    """
    if not vols or len(vols) != len(masks):
        raise ValueError(f"fuse_volumes: need one mask per volume, got {len(vols)} volumes and {len(masks)} masks")
    shape = vols[0].shape
    for i, (vol, mask) in enumerate(zip(vols, masks)):
        if vol.shape != shape or mask.shape != (shape[0], 1, *shape[2:]):
            raise ValueError(f"fuse_volumes: view {i} has volume {tuple(vol.shape)} and mask {tuple(mask.shape)}, "
                             f"expected {tuple(shape)} and {(shape[0], 1, *shape[2:])}")
    if not mask_aware:
        n = len(vols) if n_views is None else n_views
        if n < len(vols):
            raise ValueError(f"fuse_volumes: n_views {n} is less than the {len(vols)} volumes given")
        out = vols[0].clone(memory_format=torch.contiguous_format)  # never writes into the caller's volume
        for vol in vols[1:]:
            out += vol
        return out.div_(n)
    num = sum(vol * mask for vol, mask in zip(vols, masks))          # (B, C, X, Y, Z)
    den = sum(masks).clamp(min=1)                                    # (B, 1, X, Y, Z)
    return (num / den).contiguous()
