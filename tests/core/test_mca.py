"""MFS, the scale attention of MCA (emiff_core/model/mca.py, docs/model.md#mca-mfc-and-mfs): a hand-computed
case, and the vehicle half's infrastructure path is MFS over the MFC outputs, not a mean over scales."""
import math

import torch

from emiff_core.model.config import resolve
from emiff_core.model.mca import mfs
from emiff_core.model.vehicle_half import VehicleHalf


def _const(values, H=3, W=2):
    """(1, C, H, W) map whose channel c is values[c] everywhere."""
    return torch.tensor(values, dtype=torch.float64)[None, :, None, None].expand(1, len(values), H, W).clone()


def test_mfs_by_hand():
    # C = 2: q = GAP(f_veh) = (1, 0); k_m = GAP(f^m) = (2, 0), (0, 0), (-2, 0), (0, 5)
    f_veh = _const([1.0, 0.0])
    keys = [(2.0, 0.0), (0.0, 0.0), (-2.0, 0.0), (0.0, 5.0)]
    feats = [_const(list(k)) for k in keys]
    # scores q . k_m / sqrt(C) = (sqrt 2, 0, -sqrt 2, 0); softmax over the 4 scales
    e = [math.exp(math.sqrt(2)), 1.0, math.exp(-math.sqrt(2)), 1.0]
    w = [x / sum(e) for x in e]                     # 0.6290, 0.1530, 0.0372, 0.1530 (rounded)
    want = [sum(wm * k[c] for wm, k in zip(w, keys)) for c in range(2)]
    out = mfs(f_veh, feats)
    assert out.shape == (1, 2, 3, 2)
    torch.testing.assert_close(out, _const(want))
    # not the mean over scales, which would give (0, 1.25)
    assert abs(want[0] - 0.0) > 1.0 and abs(want[1] - 1.25) > 0.4


def test_mfs_weights_are_per_frame_and_sum_to_one():
    # two frames with opposite queries pick opposite scales; equal keys give the plain mean
    f_veh = torch.cat([_const([10.0, 0.0]), _const([-10.0, 0.0])])          # (2, 2, 3, 2)
    feats = [torch.cat([_const([1.0, 7.0])] * 2), torch.cat([_const([-1.0, 3.0])] * 2)]
    out = mfs(f_veh, feats)
    s = 10.0 * 1.0 / math.sqrt(2)
    w0 = math.exp(s) / (math.exp(s) + math.exp(-s))                         # frame 0 prefers scale 0
    torch.testing.assert_close(out[0, :, 0, 0], torch.tensor([w0 - (1 - w0), 7 * w0 + 3 * (1 - w0)],
                                                             dtype=torch.float64))
    torch.testing.assert_close(out[1, :, 0, 0], torch.tensor([(1 - w0) - w0, 7 * (1 - w0) + 3 * w0],
                                                             dtype=torch.float64))
    same = [_const([2.0, 4.0]), _const([2.0, 4.0]), _const([2.0, 4.0]), _const([2.0, 4.0])]
    torch.testing.assert_close(mfs(_const([3.0, -1.0]), same), _const([2.0, 4.0]))


def test_vehicle_half_infra_path_is_mfs_of_the_mfc_outputs():
    torch.manual_seed(0)
    cfg = resolve("tiny")
    veh = VehicleHalf(cfg).eval()
    B, c, h, w = 2, cfg.fc_channels, 16, 24                                  # tiny: f_T (B, 1, 16, 24)
    f_T = torch.randn(B, c, h, w)
    # a strong query (GAP = a large per-channel constant): the untrained MFC outputs are small, so the
    # scores q . k_m are far from equal only for a large q
    f_veh = (torch.randn(B, cfg.channels) * 2000.0)[:, :, None, None].expand(B, cfg.channels, 2 * h, 2 * w)
    with torch.no_grad():
        out = veh.infra_feature(f_T, f_veh)                                  # (B, C, 32, 48)
        hats = veh.mfc_i(veh.ms_block(veh.decoder(f_T)))                     # 4 x (B, C, 32, 48)
    stack = torch.stack(hats, 1)                                             # (B, 4, C, H, W)
    q, k = f_veh.mean((2, 3)), stack.mean((3, 4))                            # (B, C), (B, 4, C)
    wts = torch.softmax((k * q[:, None]).sum(-1) / math.sqrt(cfg.channels), 1)   # (B, 4)
    torch.testing.assert_close(out, (wts[:, :, None, None, None] * stack).sum(1))
    assert not torch.allclose(out, stack.mean(1), atol=1e-4)                 # the attention matters here
    assert (wts.max(1).values - wts.min(1).values).min() > 1e-3
