"""The two halves (what the nodes run) against the training composition, on the tiny preset."""
import pytest
import torch

from emiff_core.model.config import resolve
from emiff_core.model.detector import EmiffDetector, PairBatch, load_half, split_state_dict
from emiff_core.model.infra_half import InfraHalf
from emiff_core.model.summary import example_batch
from emiff_core.model.vehicle_half import VehicleHalf

CFG = resolve("tiny")


@pytest.fixture(scope="module")
def setup():
    torch.manual_seed(0)
    det = EmiffDetector(CFG).eval()
    with torch.no_grad():                     # non-trivial BN statistics, so eval mode is not the identity
        for m in det.modules():
            if isinstance(m, torch.nn.modules.batchnorm._BatchNorm):
                m.running_mean.uniform_(-0.1, 0.1)
                m.running_var.uniform_(0.5, 1.5)
    return det, example_batch(CFG, B=2, seed=1)


def _halves(det):
    infra_sd, vehicle_sd = split_state_dict(det.state_dict())
    inf, veh = InfraHalf(CFG).eval(), VehicleHalf(CFG).eval()
    inf.load_state_dict(infra_sd)
    load_half(veh, det.state_dict())
    return inf, veh


def _same(a, b):
    return all(torch.equal(getattr(a, k), getattr(b, k)) for k in ("cls", "reg", "dir"))


def test_halves_equal_detector(setup):
    det, batch = setup
    inf, veh = _halves(det)
    with torch.no_grad():
        ref = det(batch)
        f_T = inf(batch.inf_img)                                     # what crosses the link
        out = veh(batch.veh_img, batch.veh, f_T, batch.inf)
    assert f_T.shape == (2, 1, 16, 24)
    assert _same(ref, out)
    assert len(veh.head.predict(out)) == 2


def test_halves_share_no_module_and_keys_are_prefixed(setup):
    det, _ = setup
    assert all(k.startswith(("infra.", "vehicle.")) for k in det.state_dict())
    inf, veh = _halves(det)
    ids_i = {id(m) for m in inf.modules()} | {p.data_ptr() for p in inf.parameters()}
    ids_v = {id(m) for m in veh.modules()} | {p.data_ptr() for p in veh.parameters()}
    assert not ids_i & ids_v
    with pytest.raises(ValueError, match="neither"):
        split_state_dict({"backbone.conv1.weight": torch.zeros(1)})


def test_vehicle_only_fallback(setup):
    det, batch = setup
    _, veh = _halves(det)
    with torch.no_grad():
        full = det(batch)
        alone = veh(batch.veh_img, batch.veh, None, None)            # no infra feature arrived
        f_T = det.infra(batch.inf_img)
        invalid = veh(batch.veh_img, batch.veh, f_T, batch.inf, torch.tensor([False, False]))
        mixed = veh(batch.veh_img, batch.veh, f_T, batch.inf, torch.tensor([True, False]))
    assert not torch.equal(full.cls, alone.cls)                      # the infra view changes the result
    assert torch.isfinite(alone.cls).all() and torch.isfinite(alone.reg).all()
    # mask-aware fusion: an invalid infra view is exactly no infra view, frame by frame (docs/model.md#voxel-fusion deviation)
    # (close, not bit-equal: the convs run on a different batch size, 2B vs B camera views in CCM)
    for k in ("cls", "reg", "dir"):
        torch.testing.assert_close(getattr(invalid, k), getattr(alone, k), rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(mixed.cls[0], full.cls[0], rtol=1e-5, atol=1e-5)
    torch.testing.assert_close(mixed.cls[1], alone.cls[1], rtol=1e-5, atol=1e-5)
    assert (full.cls[1] - alone.cls[1]).abs().max() > 1e-3


def test_infra_dropout_only_in_training():
    veh = VehicleHalf(resolve("tiny", infra_dropout=1.0))
    assert veh.eval()._valid(None, 3, torch.device("cpu")).all()
    assert not veh.train()._valid(None, 3, torch.device("cpu")).any()


def test_training_step_gradients_and_frozen_parts(setup):
    det = EmiffDetector(CFG, wire="int8-per-channel")
    det.load_state_dict(setup[0].state_dict())
    det.train()
    batch = example_batch(CFG, B=2, seed=2)
    X, Y, _ = CFG.n_voxels
    gt = [det.vehicle.head.anchors[(Y // 2 * X + X // 3) * 2, :].reshape(1, 7).clone() for _ in range(2)]
    losses = det.loss(det(batch), gt)
    sum(losses.values()).backward()
    assert all(torch.isfinite(v) for v in losses.values()) and losses["loss_bbox"] > 0
    assert det.infra.encoder.channel[0].weight.grad.abs().sum() > 0     # gradient crosses the simulated link
    assert det.infra.backbone.layer1[0].conv1.weight.grad is None        # stem + layer1 frozen (docs/model.md#backbones-and-fpn)
    assert det.infra.backbone.layer2[0].conv1.weight.grad is not None
    assert not det.vehicle.backbone.bn1.training and not det.vehicle.backbone.layer4[0].bn1.weight.requires_grad
    assert det.vehicle.mfc_v.dcn[0].dcn.conv_offset.weight.grad is not None


@pytest.mark.parametrize("variant", ["emiff_b", "veh_only", "inf_only"])
def test_variants_run(variant):
    torch.manual_seed(0)
    det = EmiffDetector(resolve("tiny", variant)).eval()
    b = example_batch(CFG, B=1)
    if variant == "inf_only":
        b = PairBatch(None, b.inf_img, None, b.inf)
    with torch.no_grad():
        out = det(b)
    X, Y, _ = CFG.n_voxels
    assert out.cls.shape == (1, 2, Y, X)
    if variant == "veh_only":
        assert det.infra is None
    if variant == "emiff_b":
        assert det.infra(b.inf_img).shape == (1, CFG.channels, 32, 48)      # P2 crosses the link
