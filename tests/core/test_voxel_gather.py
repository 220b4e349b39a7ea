"""Voxel sampling by gathering the pixel grid_sample picks (emiff_core/model/voxel.py): the values, masks,
mask-aware mean and gradients equal a plain grid_sample implementation of the same sampling, bit for bit."""
from __future__ import annotations

import numpy as np
import pytest
import torch
import torch.nn.functional as F

from emiff_core.model.voxel import (fuse_volumes, nearest_pixels, sample_masked_mean, sample_mean, sample_view,
                                    sampling_grid)
from tests.core.test_voxel import CFG, E_INF, E_VEH, FEAT_HW, K_INF, K_VEH, make_view


def reference_sample(feat, view):
    """The sampling as first written: grid_sample over all channels, then the (X, Y, Z) permutation; the mask
    from the rounding formula of grid_sample's nearest mode."""
    B, C, h, w = feat.shape
    X, Y, Z = CFG.n_voxels
    grid, depth = sampling_grid(view, CFG)
    s = F.grid_sample(feat, grid, mode="nearest", padding_mode="zeros", align_corners=True)   # (B, C, 1, N)
    vol = s.reshape(B, C, Z, Y, X).permute(0, 1, 4, 3, 2)
    ix = torch.round((grid[..., 0] + 1) / 2 * (w - 1)).squeeze(1)
    iy = torch.round((grid[..., 1] + 1) / 2 * (h - 1)).squeeze(1)
    inside = (ix >= 0) & (ix <= w - 1) & (iy >= 0) & (iy <= h - 1) & (depth > 0)
    return vol, inside.to(feat.dtype).reshape(B, 1, Z, Y, X).permute(0, 1, 4, 3, 2)


def views():
    return make_view([K_VEH, K_INF], [E_VEH, E_INF], [False, True]), make_view([K_INF, K_VEH], [E_INF, E_VEH], [True, False])


def test_nearest_pixels_is_the_pixel_grid_sample_reads():
    torch.manual_seed(0)
    h, w = 5, 7
    # random points, points exactly half-way between pixels (rounding ties), and points just outside
    ties = torch.tensor([[(2 * (i + 0.5) / (w - 1)) - 1, (2 * (j + 0.5) / (h - 1)) - 1] for i in range(w) for j in range(h)])
    pts = torch.cat([torch.rand(500, 2) * 2.4 - 1.2, ties, torch.tensor([[-1.0, -1.0], [1.0, 1.0], [1.2, 0.0]])])
    grid = pts.view(1, 1, -1, 2)
    feat = torch.randn(1, 1, h, w)
    want = F.grid_sample(feat, grid, mode="nearest", padding_mode="zeros", align_corners=True).view(-1)
    px = nearest_pixels(grid, h, w)[0]
    got = torch.where(px >= 0, feat.view(-1)[px.clamp(min=0)], torch.zeros(()))
    assert torch.equal(got, want)
    assert (px < 0).any() and (px >= 0).any()


def test_sample_view_equals_grid_sample():
    torch.manual_seed(1)
    for view in views():
        feat = torch.randn(2, 6, *FEAT_HW)
        vol, mask = sample_view(feat, view, CFG)
        ref_vol, ref_mask = reference_sample(feat, view)
        assert vol.is_contiguous() and torch.equal(vol, ref_vol) and torch.equal(mask, ref_mask)
        assert 0 < float(mask.mean()) < 1


@pytest.mark.parametrize("keep", [None, [True, False]])
def test_masked_mean_equals_sample_view_and_fuse_volumes(keep):
    torch.manual_seed(2)
    v, i = views()
    feats = [torch.randn(2, 6, *FEAT_HW), torch.randn(2, 6, *FEAT_HW)]
    vol_v, m_v = reference_sample(feats[0], v)
    vol_i, m_i = reference_sample(feats[1], i)
    k = None if keep is None else torch.tensor(keep)
    if k is not None:
        kf = k.float()[:, None, None, None, None]
        vol_i, m_i = vol_i * kf, m_i * kf
    want = fuse_volumes([vol_v, vol_i], [m_v, m_i], mask_aware=True)
    got = sample_masked_mean(feats, [v, i], CFG, k)
    assert got.is_contiguous() and torch.equal(got, want)
    one = sample_masked_mean(feats[:1], [v], CFG)
    assert torch.equal(one, fuse_volumes([reference_sample(feats[0], v)[0]], [m_v], mask_aware=True))


def test_plain_mean_equals_the_grid_sample_mean():
    torch.manual_seed(3)
    v, i = views()
    feats = [torch.randn(2, 6, *FEAT_HW), torch.randn(2, 6, *FEAT_HW)]
    want = (reference_sample(feats[0], v)[0] + reference_sample(feats[1], i)[0]) / 2
    assert torch.equal(sample_mean(feats, [v, i], CFG, 2), want.contiguous())


def test_gradients_equal_grid_sample_gradients():
    """Training goes through the gather too: d(loss)/d(feature) equals grid_sample's (up to summation order)."""
    torch.manual_seed(4)
    v, i = views()
    base = [torch.randn(2, 6, *FEAT_HW), torch.randn(2, 6, *FEAT_HW)]
    w = torch.randn(2, 6, *CFG.n_voxels)

    def grads(fn):
        feats = [b.clone().requires_grad_(True) for b in base]
        (fn(feats) * w).sum().backward()
        return [f.grad for f in feats]

    def ref(feats):
        (a, ma), (b, mb) = reference_sample(feats[0], v), reference_sample(feats[1], i)
        return fuse_volumes([a, b], [ma, mb], mask_aware=True)
    got, want = grads(lambda f: sample_masked_mean(f, [v, i], CFG)), grads(ref)
    for g, r in zip(got, want):
        np.testing.assert_allclose(g.numpy(), r.numpy(), rtol=1e-5, atol=1e-5)   # scatter-add order
        assert float(g.abs().sum()) > 0
