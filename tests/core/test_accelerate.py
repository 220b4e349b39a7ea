"""The fast inference path (emiff_core/model/accelerate.py) equals eager within 1e-4: both halves, head maps
and final boxes/scores, flipped and unflipped views; and the pieces it is made of."""
from __future__ import annotations

import numpy as np
import pytest
import torch
from torch import nn

from emiff_core.model.accelerate import EAGER, FastOptions, Traced, accelerate, fold_bn
from emiff_core.model.config import resolve
from emiff_core.model.detector import EmiffDetector
from emiff_core.model.summary import example_batch

TOL = 1e-4
STEPS = [FastOptions(fold_neck=False, channels_last=False, jit=False), FastOptions(channels_last=False, jit=False),
         FastOptions(jit=False), FastOptions()]


def random_bn_stats(model: nn.Module, seed: int) -> None:
    """BN running statistics and affine parameters far from identity, so folding them really computes."""
    g = torch.Generator().manual_seed(seed)
    with torch.no_grad():
        for m in model.modules():
            if isinstance(m, nn.modules.batchnorm._BatchNorm):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(n, generator=g) * 2 + 0.2)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)


@pytest.fixture(scope="module")
def model() -> EmiffDetector:
    torch.manual_seed(3)
    m = EmiffDetector(resolve("tiny", score_thr=0.2))
    random_bn_stats(m, 3)
    return m.eval()


@pytest.fixture(scope="module")
def batch(model):
    b = example_batch(model.cfg, 2, seed=4)
    b.veh.flip = torch.tensor([False, True])     # one frame of each: flip is handled outside the traced modules
    b.inf.flip = torch.tensor([True, False])
    # shift the classifier so that about 40 anchors per frame pass score_thr (an untrained head gives none)
    with torch.no_grad():
        cls = model(b).cls
        top = cls.flatten(1).topk(40, dim=1).values[:, -1].min()
        model.vehicle.head.conv_cls.bias -= top - 1.0
    return b


def max_diff(a, b) -> float:
    """Head maps: scores (sigmoid of the logits, which are in the hundreds with this spread classifier), box
    deltas and direction logits."""
    d = [float((a.cls.sigmoid() - b.cls.sigmoid()).abs().max())]
    return max(d + [float((getattr(a, k) - getattr(b, k)).abs().max()) for k in ("reg", "dir")])


@pytest.mark.parametrize("opts", STEPS, ids=["fold_bn", "fold_neck", "channels_last", "jit"])
def test_fast_equals_eager_both_halves(model, batch, opts):
    with torch.no_grad():
        f_T = model.infra(batch.inf_img)
        ref = model.vehicle(batch.veh_img, batch.veh, f_T, batch.inf)
        fi, fv = accelerate(model.infra, opts), accelerate(model.vehicle, opts)
        for _ in range(2):                        # the second call runs the traced (cached) graphs
            f_T_fast = fi(batch.inf_img)
            out = fv(batch.veh_img, batch.veh, f_T, batch.inf)
    assert float((f_T_fast - f_T).abs().max()) < TOL
    assert max_diff(out, ref) < TOL
    want, got = model.predict(ref), fv.head.predict(out)
    assert sum(len(d) for d in want) > 0
    for w, g in zip(want, got):
        assert len(w) == len(g)
        np.testing.assert_allclose(g.boxes, w.boxes, atol=TOL)
        np.testing.assert_allclose(g.scores, w.scores, atol=TOL)


def test_stages_computed_ahead_give_the_same_numbers(model, batch):
    """What a node computes while a frame waits (f_veh, the infra scales) gives bit-identical head maps."""
    from emiff_core.model.vehicle_half import Early
    for half in (model.vehicle, accelerate(model.vehicle)):
        with torch.no_grad():
            f_T = model.infra(batch.inf_img)
            ref = half(batch.veh_img, batch.veh, f_T, batch.inf)
            early = Early(half.vehicle_feature(batch.veh_img), half.infra_scales(f_T))
            got = half(batch.veh_img, batch.veh, f_T, batch.inf, early=early)
            only_veh = half(batch.veh_img, batch.veh, f_T, batch.inf, early=Early(f_veh=early.f_veh))
        for k in ("cls", "reg", "dir"):
            assert torch.equal(getattr(got, k), getattr(ref, k)) and torch.equal(getattr(only_veh, k), getattr(ref, k))
        with torch.no_grad():   # and they are really used: a wrong f_veh changes the output
            wrong = half(batch.veh_img, batch.veh, f_T, batch.inf, early=Early(f_veh=early.f_veh * 0))
        assert not torch.equal(wrong.cls, ref.cls)


def test_vehicle_only_fast_equals_eager(model, batch):
    fv = accelerate(model.vehicle)
    with torch.no_grad():
        ref = model.vehicle(batch.veh_img, batch.veh, None, None)
        out = fv(batch.veh_img, batch.veh, None, None)
    assert max_diff(out, ref) < TOL


def test_accelerate_leaves_the_model_alone_and_folds_every_conv_bn(model):
    before = {k: v.clone() for k, v in model.state_dict().items()}
    half = accelerate(model.vehicle, FastOptions(channels_last=False, jit=False))
    assert all(torch.equal(v, model.state_dict()[k]) for k, v in before.items())
    left = [n for n, m in half.named_modules() if isinstance(m, nn.modules.batchnorm._BatchNorm)]
    # what stays: BN after the deformable conv (not an nn.Conv) and CCM's BatchNorm1d on camera vectors
    assert all(n.endswith(".bn") or n.endswith("bn_cam") for n in left), left
    assert fold_bn(accelerate(model.infra, EAGER)) > 0


def test_traced_module_is_made_once_per_input_shape():
    conv = nn.Sequential(nn.Conv2d(3, 4, 3, padding=1), nn.ReLU()).eval()
    t = Traced(conv)
    with torch.no_grad():
        for shape in ((1, 3, 8, 8), (1, 3, 8, 8), (1, 3, 16, 8)):
            x = torch.randn(shape)
            assert torch.allclose(t(x), conv(x), atol=1e-6)
    assert len(t.cache) == 2


def test_accelerate_rejects_other_modules():
    with pytest.raises(ValueError, match="InfraHalf or a VehicleHalf"):
        accelerate(nn.Linear(2, 2))


@pytest.mark.parametrize("variant", ["emiff_b", "emiff_bev", "emiff_ccm", "emiff_mca", "emiff_mca_ccm"])
def test_other_variants_fast_equals_eager(variant):
    """EMIFF_B (no MCA/CCM/FC), EMIFF_BEV (a second 3D neck, neck3d_i, also accelerated) and the other
    ablation rows (emiff_ccm's infrastructure half runs an MFC, which does not trace whole)."""
    torch.manual_seed(5)
    m = EmiffDetector(resolve("tiny", variant)).eval()
    random_bn_stats(m, 5)
    b = example_batch(m.cfg, 1, seed=6)
    with torch.no_grad():
        f_T = m.infra(b.inf_img)
        ref = m.vehicle(b.veh_img, b.veh, f_T, b.inf)
        fi, fv = accelerate(m.infra), accelerate(m.vehicle)
        for _ in range(2):
            f_fast, out = fi(b.inf_img), fv(b.veh_img, b.veh, f_T, b.inf)
    # EMIFF_B sends P2 itself (values in the tens): f_T within float32 rounding, relative; head maps within 1e-4
    assert float((f_fast - f_T).abs().max() / f_T.abs().max()) < 1e-5 and max_diff(out, ref) < TOL
