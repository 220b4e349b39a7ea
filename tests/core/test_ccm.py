"""CCM (emiff_core/model/ccm.py): the camera 16-vector by hand, including the flip quirk (docs/model.md#ccm), and the module."""
import torch

from emiff_core.model.ccm import CCM, camera_vector
from emiff_core.model.views import ViewBatch


def _views():
    K = torch.tensor([[[1000.0, 0.0, 960.0], [0.0, 1100.0, 540.0], [0.0, 0.0, 1.0]],
                      [[2000.0, 0.0, 950.0], [0.0, 2100.0, 530.0], [0.0, 0.0, 1.0]]])
    E = torch.eye(4).repeat(2, 1, 1)
    E[0, :3, :3] = torch.tensor([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    E[0, :3, 3] = torch.tensor([0.5, 1.5, -2.0])
    E[1, :3, 3] = torch.tensor([10.0, -20.0, 30.0])
    return ViewBatch(K=K, E=E, scale=torch.tensor([[0.5, 0.5], [0.25, 0.3]]), flip=torch.tensor([False, True]),
                     img_w=torch.tensor([960.0, 480.0]), pad_hw=(544, 960))


def test_camera_vector_by_hand_with_flip_quirk():
    v = camera_vector(_views())
    # frame 0, no flip: [sw*fx, sh*fy, sw*cx, sh*cy] then [R|t] row-major
    assert v[0].tolist() == [500.0, 550.0, 480.0, 270.0,
                             0.0, -1.0, 0.0, 0.5, 0.0, 0.0, -1.0, 1.5, 1.0, 0.0, 0.0, -2.0]
    # frame 1, flipped: ida row0 = (-sw, 0, 0, W_img) times K4 (4th column 0) -> fx' = -sw*fx, cx' = -sw*cx
    expect = [-0.25 * 2000.0, 0.3 * 2100.0, -0.25 * 950.0, 0.3 * 530.0,
              1.0, 0.0, 0.0, 10.0, 0.0, 1.0, 0.0, -20.0, 0.0, 0.0, 1.0, 30.0]
    torch.testing.assert_close(v[1], torch.tensor(expect))
    # and it is exactly ida @ K4 of the official code
    sw, sh, W = 0.25, 0.3, 480.0
    ida = torch.tensor([[-sw, 0, 0, W], [0, sh, 0, 0], [0, 0, 1, 0], [0, 0, 0, 1.0]])
    K4 = torch.eye(4)
    K4[:3, :3] = _views().K[1]
    K4[:3, 3] = 0
    M = ida @ K4
    torch.testing.assert_close(v[1, :4], torch.stack([M[0, 0], M[1, 1], M[0, 2], M[1, 2]]))


def test_ccm_param_count_and_shared_module_shapes():
    assert sum(p.numel() for p in CCM(64, 64).parameters()) == 54816   # docs/model.md#parameter-counts
    torch.manual_seed(0)
    ccm = CCM(8, 8).eval()
    f_v, f_i = torch.randn(2, 8, 5, 6), torch.randn(2, 8, 5, 6)
    out_v, out_i = ccm([f_v, f_i], [_views(), _views()])
    assert out_v.shape == out_i.shape == (2, 8, 5, 6)
    # manual composition: same weights for both cameras; mask from the (eval-mode BN-normalised) vector
    vec = camera_vector(_views())
    m = ccm.se(ccm.mlp(ccm.bn_cam(vec)))
    torch.testing.assert_close(out_i, ccm.out(ccm.feat(f_i) * m[:, :, None, None]))
    torch.testing.assert_close(out_v, ccm.out(ccm.feat(f_v) * m[:, :, None, None]))


def _hand_ccm() -> CCM:
    """CCM(1, 1) with weights set by hand: the mask is sigmoid(relu(K00' / 1000)) and the feature branch is
    the identity up to the BNs' 1/sqrt(1 + eps), so the output can be computed by hand."""
    ccm = CCM(1, 1).eval()
    with torch.no_grad():
        for p in ccm.parameters():
            p.zero_()
        ccm.bn_cam.weight.fill_(1.0)                  # running mean 0, var 1: v / sqrt(1 + eps)
        ccm.mlp[0].weight[0, 0] = 1e-3                # reads K00' = sign * sw * fx
        ccm.mlp[3].weight.fill_(1.0)
        ccm.se[0].weight.fill_(1.0)
        ccm.se[2].weight.fill_(1.0)
        ccm.feat[0].weight[0, 0, 1, 1] = 1.0          # centre tap: the identity
        ccm.feat[1].weight.fill_(1.0)
        ccm.out.weight.fill_(1.0)
    return ccm


def test_ccm_by_hand_mask_gates_the_channels_and_the_flip_quirk_changes_it():
    ccm = _hand_ccm()
    bn = 1.0 / (1.0 + 1e-5) ** 0.5
    x = torch.full((2, 1, 3, 4), 2.0)
    out = ccm([x], [_views()])[0]
    # frame 0: K00' = 0.5 * 1000 = 500 -> mask sigmoid(0.5 * bn); frame 1 is flipped: K00' = -0.25 * 2000
    # = -500 -> relu gives 0 -> mask sigmoid(0) = 0.5 (without the quirk it would be sigmoid(0.5 * bn))
    m0 = torch.sigmoid(torch.tensor(0.5 * bn)).item()
    torch.testing.assert_close(out[0], torch.full((1, 3, 4), 2.0 * bn * m0))
    torch.testing.assert_close(out[1], torch.full((1, 3, 4), 2.0 * bn * 0.5))
    assert abs(m0 - 0.5) > 0.1


def test_vehicle_half_applies_ccm_to_both_features():
    from emiff_core.model.config import resolve
    from emiff_core.model.summary import example_batch
    from emiff_core.model.vehicle_half import VehicleHalf
    torch.manual_seed(4)
    cfg = resolve("tiny")
    veh = VehicleHalf(cfg).eval()
    b = example_batch(cfg, B=2, seed=2)
    f_T = torch.randn(2, cfg.fc_channels, 16, 24)
    with torch.no_grad():
        f_veh, f_inf = veh.features(b.veh_img, b.veh, f_T, b.inf)
        raw_v = veh.vehicle_feature(b.veh_img)
        raw_i = veh.infra_feature(f_T, raw_v)
        want_v, want_i = veh.ccm([raw_v, raw_i], [b.veh, b.inf])
    torch.testing.assert_close(f_veh, want_v)
    torch.testing.assert_close(f_inf, want_i)
    assert not torch.allclose(f_veh, raw_v) and not torch.allclose(f_inf, raw_i)


def test_single_camera_vector_in_training_uses_running_stats():
    torch.manual_seed(2)
    ccm = CCM(8, 8).train()
    ccm.bn_cam.running_mean.uniform_(-1, 1)
    f = torch.randn(1, 8, 4, 4)
    v = _views()[0:1]
    out = ccm([f], [v])[0]                     # BatchNorm1d alone would refuse one vector in training
    m = ccm.se(ccm.mlp(ccm.bn_cam.eval()(camera_vector(v))))
    ccm.bn_cam.train()
    torch.testing.assert_close(out, ccm.out(ccm.feat(f) * m[:, :, None, None]))
