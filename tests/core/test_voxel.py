"""Point-sampling voxel fusion and the 3D neck (docs/model.md#voxel-fusion, docs/model.md#3d-neck-head-and-losses, docs/model.md#parameter-counts).

The projections are computed by hand here in float64 numpy (pinhole formula, resize, flip, padded
normaliser, align_corners=True nearest rounding) and compared with what sample_view fetched.
"""
from __future__ import annotations

import numpy as np
import pytest
import torch

from emiff_core.model.anchors import make_anchors
from emiff_core.model.config import resolve
from emiff_core.model.head import AnchorHead
from emiff_core.model.neck3d import ImVoxelNeck
from emiff_core.model.views import ViewBatch
from emiff_core.model.voxel import fuse_volumes, sample_view, voxel_centers

CFG = resolve("tiny")                       # 31 x 36 x 4 voxels over the paper's range
STORED_WH = (1920, 1080)
SCALE = (0.1, 0.104)                        # sw != sh, so a swap would show
IMG_W = STORED_WH[0] * SCALE[0]             # 192: resized width, equal to the padded width
PAD_HW = (128, 192)
FEAT_HW = (32, 48)                          # stride 4 of the padded image


def look_at(pos, target) -> np.ndarray:
    """vehicle_lidar -> camera (x right, y down, z forward) for a camera at pos looking at target."""
    fwd = np.subtract(target, pos, dtype=np.float64)
    fwd /= np.linalg.norm(fwd)
    right = np.cross(fwd, [0.0, 0.0, 1.0])
    right /= np.linalg.norm(right)
    down = np.cross(fwd, right)
    R = np.stack([right, down, fwd])
    E = np.eye(4)
    E[:3, :3], E[:3, 3] = R, -R @ np.asarray(pos, dtype=np.float64)
    return E


K_VEH = np.array([[1000.0, 0, 960], [0, 1000.0, 540], [0, 0, 1]])
K_INF = np.array([[1250.0, 0, 940], [0, 1210.0, 560], [0, 0, 1]])
# vehicle-like: 1.5 m up, 10 m into the grid, looking ahead and slightly left (voxels behind it exist)
E_VEH = look_at([10.0, 0.0, -0.2], [60.0, 4.0, -1.5])
# infra-like: a pole 6 m up, to the front right, looking down across the road
E_INF = look_at([55.0, -25.0, 6.0], [35.0, 5.0, -1.5])


def make_view(Ks, Es, flips) -> ViewBatch:
    B = len(Ks)
    return ViewBatch(K=torch.tensor(np.stack(Ks), dtype=torch.float32),
                     E=torch.tensor(np.stack(Es), dtype=torch.float32),
                     scale=torch.tensor([SCALE] * B, dtype=torch.float32),
                     flip=torch.tensor(flips, dtype=torch.bool),
                     img_w=torch.full((B,), IMG_W), pad_hw=PAD_HW)


def coded_feature(B: int) -> torch.Tensor:
    """(B, 3, h, w): channel 0 = row, 1 = column, 2 = 1 + b, so a sample says where it was read."""
    h, w = FEAT_HW
    rows = torch.arange(h, dtype=torch.float32)[:, None].expand(h, w)
    cols = torch.arange(w, dtype=torch.float32)[None, :].expand(h, w)
    return torch.stack([torch.stack([rows, cols, torch.full((h, w), 1.0 + b)]) for b in range(B)])


def hand_projection(K, E, flip: bool):
    """Expected (row, col, in-image, depth, ambiguous) for every voxel, indexed [ix, iy, iz]."""
    x0, y0, z0, x1, y1, z1 = CFG.point_cloud_range
    X, Y, Z = CFG.n_voxels
    xs = x0 + (np.arange(X) + 0.5) * (x1 - x0) / X
    ys = y0 + (np.arange(Y) + 0.5) * (y1 - y0) / Y
    zs = z0 + (np.arange(Z) + 0.5) * (z1 - z0) / Z
    p = np.stack(np.meshgrid(xs, ys, zs, indexing="ij"), axis=-1)        # (X, Y, Z, 3)
    if flip:
        p = p * [1, -1, 1]
    cam = p @ E[:3, :3].T + E[:3, 3]
    depth = cam[..., 2]
    u = (K[0, 0] * cam[..., 0] / depth + K[0, 2]) * SCALE[0]
    v = (K[1, 1] * cam[..., 1] / depth + K[1, 2]) * SCALE[1]
    if flip:
        u = IMG_W - u
    h, w = FEAT_HW
    fc, fr = u / PAD_HW[1] * (w - 1), v / PAD_HW[0] * (h - 1)           # align_corners=True
    ambiguous = (np.abs(fc % 1 - 0.5) < 1e-3) | (np.abs(fr % 1 - 0.5) < 1e-3)
    col, row = np.round(fc), np.round(fr)
    inside = (col >= 0) & (col <= w - 1) & (row >= 0) & (row <= h - 1)
    return row, col, inside, depth, ambiguous


@pytest.mark.parametrize("K,E", [(K_VEH, E_VEH), (K_INF, E_INF)], ids=["vehicle", "infra"])
def test_sample_view_reads_the_hand_projected_pixel(K, E):
    view = make_view([K, K], [E, E], [False, True])
    vol, mask = sample_view(coded_feature(2), view, CFG)
    X, Y, Z = CFG.n_voxels
    assert vol.shape == (2, 3, X, Y, Z) and mask.shape == (2, 1, X, Y, Z)
    for b, flip in enumerate([False, True]):
        row, col, inside, depth, amb = hand_projection(K, E, flip)
        ok = ~amb
        got = vol[b].numpy()                                              # (3, X, Y, Z)
        want = np.where(inside, np.stack([row, col, np.full_like(row, 1.0 + b)]), 0.0)
        np.testing.assert_array_equal(got[:, ok], want[:, ok])
        np.testing.assert_array_equal(mask[b, 0].numpy()[ok], (inside & (depth > 0))[ok])
        # the grid is seen, partly missed, and partly behind the camera
        assert (inside & (depth > 0)).sum() > 50 and (~inside & (depth > 0)).sum() > 50
        assert (depth < 0).sum() > 50
        if b == 0 and K is K_VEH:
            # the paper samples behind the camera too (docs/model.md#voxel-fusion): such voxels read a feature, but the mask is 0
            behind = inside & (depth < 0) & ok
            assert behind.sum() > 0
            assert (got[2][behind] == 1).all() and (mask[0, 0].numpy()[behind] == 0).all()


def test_flipped_image_with_unflipped_points_matches_unflipped():
    """Flip (docs/model.md#input-and-schedule, docs/model.md#voxel-fusion): the mirrored image's features at the mirrored voxel equal the plain case's.

    The resized width equals the padded width here, so the mirror u -> img_w - u is an exact column
    mirror of the feature map; the y range is symmetric, so voxel iy mirrors to Y-1-iy.
    """
    assert IMG_W == PAD_HW[1] and CFG.point_cloud_range[1] == -CFG.point_cloud_range[4]
    feat = torch.randn(1, 5, *FEAT_HW)
    for K, E in [(K_VEH, E_VEH), (K_INF, E_INF)]:
        plain, m_plain = sample_view(feat, make_view([K], [E], [False]), CFG)
        flipped, m_flip = sample_view(feat.flip(-1), make_view([K], [E], [True]), CFG)
        _, _, _, _, amb = hand_projection(K, E, False)
        ok = torch.from_numpy(~amb)
        torch.testing.assert_close(flipped.flip(3)[0][:, ok], plain[0][:, ok], rtol=0, atol=0)
        torch.testing.assert_close(m_flip.flip(3)[0][:, ok], m_plain[0][:, ok], rtol=0, atol=0)
        assert plain.abs().sum() > 0


def test_batch_is_vectorised_per_sample():
    """Two samples with different cameras in one call == each alone."""
    feat = torch.randn(2, 4, *FEAT_HW)
    both, m_both = sample_view(feat, make_view([K_VEH, K_INF], [E_VEH, E_INF], [False, True]), CFG)
    one, m_one = sample_view(feat[:1], make_view([K_VEH], [E_VEH], [False]), CFG)
    two, m_two = sample_view(feat[1:], make_view([K_INF], [E_INF], [True]), CFG)
    torch.testing.assert_close(both, torch.cat([one, two]), rtol=0, atol=0)
    torch.testing.assert_close(m_both, torch.cat([m_one, m_two]), rtol=0, atol=0)


def test_voxel_centre_order_and_bins():
    X, Y, Z = CFG.n_voxels
    x0, y0, z0, x1, y1, z1 = CFG.point_cloud_range
    c = voxel_centers(CFG).double()
    dx, dy, dz = (x1 - x0) / X, (y1 - y0) / Y, (z1 - z0) / Z
    assert c.shape == (X * Y * Z, 3)
    torch.testing.assert_close(c[0], torch.tensor([x0 + dx / 2, y0 + dy / 2, z0 + dz / 2], dtype=torch.float64))
    # x fastest, then y, then z (docs/model.md#voxel-fusion): index (iz * Y + iy) * X + ix
    ix, iy, iz = 3, 5, 2
    want = torch.tensor([x0 + (ix + .5) * dx, y0 + (iy + .5) * dy, z0 + (iz + .5) * dz], dtype=torch.float64)
    torch.testing.assert_close(c[(iz * Y + iy) * X + ix], want)
    torch.testing.assert_close(c[-1], torch.tensor([x1 - dx / 2, y1 - dy / 2, z1 - dz / 2], dtype=torch.float64))


def test_fusion_of_one_and_two_views():
    feat_v, feat_i = torch.randn(1, 4, *FEAT_HW), torch.randn(1, 4, *FEAT_HW)
    vol_v, m_v = sample_view(feat_v, make_view([K_VEH], [E_VEH], [False]), CFG)
    vol_i, m_i = sample_view(feat_i, make_view([K_INF], [E_INF], [False]), CFG)
    aware = fuse_volumes([vol_v, vol_i], [m_v, m_i], mask_aware=True)
    plain = fuse_volumes([vol_v, vol_i], [m_v, m_i], mask_aware=False)
    only_v = (m_v[0, 0] == 1) & (m_i[0, 0] == 0) & (vol_i[0].abs().sum(0) == 0)   # infra reads nothing
    only_v_behind_i = (m_v[0, 0] == 1) & (m_i[0, 0] == 0) & (vol_i[0].abs().sum(0) > 0)
    both = (m_v[0, 0] == 1) & (m_i[0, 0] == 1)
    assert only_v.sum() > 10 and both.sum() > 10 and only_v_behind_i.sum() > 10
    # seen by one camera: mask-aware gives that camera's feature, the paper's mean halves it
    torch.testing.assert_close(aware[0][:, only_v], vol_v[0][:, only_v])
    torch.testing.assert_close(plain[0][:, only_v], vol_v[0][:, only_v] / 2)
    # behind the infra camera: its (sampled) feature is ignored by the mask, averaged by the paper
    torch.testing.assert_close(aware[0][:, only_v_behind_i], vol_v[0][:, only_v_behind_i])
    torch.testing.assert_close(plain[0][:, only_v_behind_i], (vol_v + vol_i)[0][:, only_v_behind_i] / 2)
    torch.testing.assert_close(aware[0][:, both], (vol_v + vol_i)[0][:, both] / 2)
    # a missing view: absent from the lists, or present with mask 0
    torch.testing.assert_close(fuse_volumes([vol_v], [m_v], True), vol_v * m_v)
    torch.testing.assert_close(fuse_volumes([vol_v, vol_i], [m_v, torch.zeros_like(m_i)], True), vol_v * m_v)
    torch.testing.assert_close(fuse_volumes([vol_v], [m_v], False, n_views=2), vol_v / 2)
    assert fuse_volumes([vol_v], [m_v], False) is not vol_v


def test_bad_inputs_raise_clear_errors():
    view = make_view([K_VEH], [E_VEH], [False])
    with pytest.raises(ValueError, match="ViewBatch.E has shape"):
        sample_view(coded_feature(1), ViewBatch(view.K, view.E[:, :3], view.scale, view.flip, view.img_w, PAD_HW), CFG)
    with pytest.raises(ValueError, match="ViewBatch.K has shape"):
        sample_view(coded_feature(2), view, CFG)
    vol, m = sample_view(coded_feature(1), view, CFG)
    with pytest.raises(ValueError, match="one mask per volume"):
        fuse_volumes([vol, vol], [m], True)


def test_paper_shapes_and_parameter_counts_on_meta():
    cfg = resolve("paper")
    X, Y, Z = cfg.n_voxels
    assert (X, Y, Z) == (248, 288, 12)
    with torch.device("meta"):
        view = ViewBatch(K=torch.empty(1, 3, 3), E=torch.empty(1, 4, 4), scale=torch.empty(1, 2),
                         flip=torch.zeros(1, dtype=torch.bool), img_w=torch.empty(1), pad_hw=(544, 960))
        vol, mask = sample_view(torch.empty(1, 64, 136, 240), view, cfg)
        fused = fuse_volumes([vol, vol], [mask, mask], mask_aware=False)
        neck = ImVoxelNeck(cfg.channels, cfg.neck_channels, Z)
        head = AnchorHead(cfg)
        bev = neck(fused)
        out = head(bev)
    assert vol.shape == (1, 64, 248, 288, 12) and mask.shape == (1, 1, 248, 288, 12)
    assert bev.shape == (1, 256, 288, 248)
    assert out.cls.shape == (1, 2, 288, 248) and out.reg.shape == (1, 14, 288, 248) and out.dir.shape == (1, 4, 288, 248)
    assert sum(p.numel() for p in neck.parameters()) == 7_523_328         # docs/model.md#parameter-counts
    assert sum(p.numel() for p in head.parameters()) == 5_140             # docs/model.md#parameter-counts
    assert make_anchors(cfg).shape == (142_848, 7)                          # 288 * 248 * 2
    # no bias on the neck's convs (docs/model.md#3d-neck-head-and-losses)
    assert all(m.bias is None for m in neck.modules() if isinstance(m, torch.nn.Conv3d))


@pytest.mark.parametrize("n_z", [4, 8, 12, 5])
def test_neck_reaches_z_one_for_other_grids(n_z):
    neck = ImVoxelNeck(8, 16, n_z).eval()
    bev = neck(torch.randn(1, 8, 7, 6, n_z))
    assert bev.shape == (1, 16, 6, 7)


def test_neck_bev_cell_follows_its_voxel_column():
    """A feature at voxel column (ix, iy) shows up around BEV[.., iy, ix] (x[..., 0].transpose(-1, -2))."""
    torch.manual_seed(0)
    neck = ImVoxelNeck(4, 8, 4).eval()               # eval BN with zero running mean: zero in -> zero out
    ix, iy = 27, 4
    vol = torch.zeros(1, 4, 31, 36, 4)
    vol[0, :, ix, iy, :] = 5.0
    with torch.no_grad():
        bev = neck(vol)[0].abs().sum(0)              # (Y, X)
    rows, cols = torch.nonzero(bev, as_tuple=True)
    assert len(rows) > 0 and bev[iy, ix] > 0
    assert (rows - iy).abs().max() <= 9 and (cols - ix).abs().max() <= 9   # 9 stacked 3x3 convs
