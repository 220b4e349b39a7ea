"""Geometry stays in full precision under autocast (CPU bf16 here; the same code path is taken on CUDA):
the voxel projection, the grid_sample coordinates and box decoding do not follow an enclosing autocast.

Without the guard, CPU bf16 autocast runs the projection matmul in bf16 and puts the sampled pixels
several px off (docs/realtime.md); the first test checks that this would really happen here, so the
second one is not trivially true.
"""
from __future__ import annotations

import torch

from emiff_core.model.config import resolve
from emiff_core.model.head import AnchorHead, HeadOutput
from emiff_core.model.voxel import project_centers, sample_view, sampling_grid, voxel_centers
from tests.core.test_voxel import CFG, E_INF, E_VEH, K_INF, K_VEH, PAD_HW, coded_feature, make_view

BF16 = dict(device_type="cpu", dtype=torch.bfloat16)


def pixels(grid: torch.Tensor) -> torch.Tensor:
    """grid_sample coordinates (B, 1, N, 2) -> padded-image pixels (u, v), float64."""
    H, W = PAD_HW
    g = grid.double()[:, 0]
    return torch.stack([(g[..., 0] + 1) / 2 * W, (g[..., 1] + 1) / 2 * H], dim=-1)


def views():
    return make_view([K_VEH, K_INF], [E_VEH, E_INF], [False, True])


def test_bare_bf16_projection_is_pixels_off():
    """The hazard the guard removes: under bf16 autocast the unguarded projection is > 1 px off."""
    pts = voxel_centers(CFG)
    u32, v32, _ = project_centers(pts, views())
    with torch.autocast(**BF16):
        u16, v16, _ = project_centers(pts, views())
    assert (u16.float() - u32).abs().max() > 1.0


def test_sampling_grid_under_bf16_autocast_is_within_a_thousandth_px():
    ref, depth_ref = sampling_grid(views(), CFG)
    with torch.autocast(**BF16):
        got, depth = sampling_grid(views(), CFG)
    assert got.dtype == torch.float32 and depth.dtype == torch.float32
    assert (pixels(got) - pixels(ref)).abs().max() < 1e-3
    assert torch.equal(depth, depth_ref)


def test_sample_view_under_bf16_autocast_reads_the_same_pixels():
    feat = coded_feature(2)                    # row / column indices: exact in bf16 at these sizes
    vol_ref, mask_ref = sample_view(feat, views(), CFG)
    with torch.autocast(**BF16):
        vol, mask = sample_view(feat.bfloat16(), views(), CFG)
    assert torch.equal(vol.float(), vol_ref) and torch.equal(mask.float(), mask_ref)


def test_head_decoding_under_bf16_autocast_equals_fp32():
    torch.manual_seed(0)
    cfg = resolve("tiny", score_thr=0.2)
    head = AnchorHead(cfg).eval()
    X, Y, _ = cfg.n_voxels
    A = head.num_anchors
    out = HeadOutput(torch.randn(1, A, Y, X) * 3, torch.randn(1, A * 7, Y, X) * 0.3, torch.randn(1, A * 2, Y, X))
    ref = head.predict(out)[0]
    with torch.autocast(**BF16):
        got = head.predict(out)[0]
    assert len(ref) > 0
    assert (got.boxes == ref.boxes).all() and (got.scores == ref.scores).all()


def test_fused_two_view_sampling_is_bit_identical_to_the_per_view_path():
    """sample_mean (one grid_sample, mean in the sampled layout) == sample_view per view + fuse_volumes."""
    from emiff_core.model.voxel import fuse_volumes, sample_mean
    torch.manual_seed(0)
    feats = [torch.randn(2, 5, 32, 48), torch.randn(2, 5, 32, 48)]
    v, i = make_view([K_VEH, K_VEH], [E_VEH, E_VEH], [False, True]), make_view([K_INF, K_INF], [E_INF, E_INF],
                                                                               [True, False])
    for keep in (None, torch.tensor([1.0, 0.0])):
        vol_v, m_v = sample_view(feats[0], v, CFG)
        vol_i, m_i = sample_view(feats[1], i, CFG)
        if keep is not None:
            vol_i = vol_i * keep[:, None, None, None, None]
        want = fuse_volumes([vol_v, vol_i], [m_v, m_i], mask_aware=False, n_views=2)
        got = sample_mean(feats, [v, i], CFG, 2, keep)
        assert got.shape == want.shape and torch.equal(got, want)
