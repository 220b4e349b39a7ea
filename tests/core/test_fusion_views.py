"""Voxel fusion over the number of views (docs/model.md#voxel-fusion): hand-computed volumes, and the
vehicle half's fusion as configured (the paper's plain mean counts two views even when one is missing;
the mask-aware mean counts the views that see each voxel)."""
import dataclasses

import torch

from emiff_core.model.config import resolve
from emiff_core.model.summary import example_views
from emiff_core.model.vehicle_half import VehicleHalf
from emiff_core.model.voxel import fuse_volumes, sample_view


def _vol(values):
    """(1, 1, 4, 1, 1) volume over 4 voxels along x."""
    return torch.tensor(values, dtype=torch.float32).reshape(1, 1, 4, 1, 1)


def test_fuse_volumes_by_hand():
    # voxel 0 seen by both cameras, 1 by the vehicle only, 2 by the infrastructure only, 3 by none
    m_v, m_i = _vol([1, 1, 0, 0]), _vol([1, 0, 1, 0])
    v, i = _vol([2, 2, 0, 0]), _vol([4, 0, 4, 0])             # sampled features are 0 where a camera sees nothing
    torch.testing.assert_close(fuse_volumes([v, i], [m_v, m_i], mask_aware=True), _vol([3, 2, 4, 0]))
    torch.testing.assert_close(fuse_volumes([v, i], [m_v, m_i], mask_aware=False), _vol([3, 1, 2, 0]))
    # one view given: mask-aware keeps it, the paper's mean with n_views=2 halves it
    torch.testing.assert_close(fuse_volumes([v], [m_v], mask_aware=True), _vol([2, 2, 0, 0]))
    torch.testing.assert_close(fuse_volumes([v], [m_v], mask_aware=False, n_views=2), _vol([1, 1, 0, 0]))
    torch.testing.assert_close(fuse_volumes([v], [m_v], mask_aware=False), _vol([2, 2, 0, 0]))


def _setup(mask_aware: bool):
    torch.manual_seed(3)
    cfg = dataclasses.replace(resolve("tiny"), mask_aware_fusion=mask_aware)
    veh = VehicleHalf(cfg).eval()
    view_v, view_i = example_views(cfg, 2, "cpu")
    f_veh = torch.randn(2, cfg.channels, 32, 48)                  # tiny: (B, C, 128/4, 192/4)
    f_inf = torch.randn(2, cfg.channels, 32, 48)
    vol_v, m_v = sample_view(f_veh, view_v, cfg)
    vol_i, m_i = sample_view(f_inf, view_i, cfg)
    return veh, (f_veh, view_v, f_inf, view_i), (vol_v, m_v, vol_i, m_i)


def test_vehicle_half_plain_mean_counts_two_views():
    veh, (f_veh, view_v, f_inf, view_i), (vol_v, m_v, vol_i, m_i) = _setup(mask_aware=False)
    assert ((m_v > 0) & (m_i > 0)).any() and ((m_v > 0) & (m_i == 0)).any()
    with torch.no_grad():
        both = veh.fuse(f_veh, view_v, f_inf, view_i, None)
        alone = veh.fuse(f_veh, view_v, None, None, None)                       # no feature arrived
        half = veh.fuse(f_veh, view_v, f_inf, view_i, torch.tensor([True, False]))
    torch.testing.assert_close(both, (vol_v + vol_i) / 2)
    torch.testing.assert_close(alone, vol_v / 2)                                # as trained: 2 views, one zero
    torch.testing.assert_close(half[0], both[0])
    torch.testing.assert_close(half[1], vol_v[1] / 2)


def test_vehicle_half_mask_aware_mean_counts_the_views_that_see_a_voxel():
    veh, (f_veh, view_v, f_inf, view_i), (vol_v, m_v, vol_i, m_i) = _setup(mask_aware=True)
    with torch.no_grad():
        both = veh.fuse(f_veh, view_v, f_inf, view_i, None)
        alone = veh.fuse(f_veh, view_v, None, None, None)
        half = veh.fuse(f_veh, view_v, f_inf, view_i, torch.tensor([False, True]))
    n = (m_v + m_i).clamp(min=1)                                                # views seeing each voxel
    torch.testing.assert_close(both, (vol_v * m_v + vol_i * m_i) / n)
    torch.testing.assert_close(alone, vol_v * m_v)
    torch.testing.assert_close(half[0], (vol_v * m_v)[0])
    torch.testing.assert_close(half[1], both[1])
