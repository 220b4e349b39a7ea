"""The 3D neck's thin-z convs as 2D convs over z-folded channels (emiff_core/model/neck_fold.py): each fold
equals its Conv3d, the folded neck equals the BN-folded ImVoxelNeck, and the convs that fold are the ones
the module says."""
from __future__ import annotations

import pytest
import torch
from torch import nn

from emiff_core.model.accelerate import fold_bn
from emiff_core.model.neck3d import ImVoxelNeck
from emiff_core.model.neck_fold import FoldedNeck, _Layout3d, fold_conv3d, should_fold

CASES = [  # (c_in, c_out, z_in, kernel, stride, padding): every conv shape of the lite and paper necks
    (8, 8, 4, (3, 3, 3), 1, 1), (8, 4, 4, (3, 3, 3), (1, 1, 2), (1, 1, 1)), (4, 4, 2, (3, 3, 3), 1, 1),
    (4, 8, 2, (3, 3, 3), (1, 1, 2), (1, 1, 1)), (8, 8, 1, (3, 3, 3), 1, 1), (8, 8, 1, (3, 3, 1), 1, (1, 1, 0)),
    (8, 8, 3, (3, 3, 3), 1, (1, 1, 0)), (6, 6, 12, (3, 3, 3), (1, 1, 2), (1, 1, 1))]


@pytest.mark.parametrize("c_in,c_out,z,k,s,p", CASES)
def test_a_folded_conv_equals_its_conv3d(c_in, c_out, z, k, s, p):
    torch.manual_seed(0)
    conv = nn.Conv3d(c_in, c_out, k, stride=s, padding=p, bias=True)
    x = torch.randn(2, c_in, 7, 5, z)
    ref = conv(x)                                                   # (2, c_out, 7, 5, z_out)
    Zo = ref.shape[-1]
    folded = fold_conv3d(conv, z)
    x2 = x.permute(0, 4, 1, 2, 3).reshape(2, z * c_in, 7, 5)        # channel z*C + c
    got = folded(x2).reshape(2, Zo, c_out, 7, 5).permute(0, 2, 3, 4, 1)
    assert got.shape == ref.shape
    torch.testing.assert_close(got, ref, atol=1e-5, rtol=1e-5)


def test_fold_conv3d_refuses_xy_strides():
    with pytest.raises(ValueError, match="x/y stride 1"):
        fold_conv3d(nn.Conv3d(2, 2, 3, stride=2, padding=1), 4)


def random_bn(neck: nn.Module) -> None:
    g = torch.Generator().manual_seed(1)
    with torch.no_grad():
        for m in neck.modules():
            if isinstance(m, nn.BatchNorm3d):
                n = m.num_features
                m.running_mean.copy_(torch.randn(n, generator=g) * 0.3)
                m.running_var.copy_(torch.rand(n, generator=g) + 0.3)
                m.weight.copy_(torch.rand(n, generator=g) + 0.5)
                m.bias.copy_(torch.randn(n, generator=g) * 0.2)


@pytest.mark.parametrize("n_z,folded_stages", [(4, 5), (12, 2), (2, 6)])
@pytest.mark.parametrize("channels_last", [True, False])
def test_folded_neck_equals_the_neck(n_z, folded_stages, channels_last):
    """lite's z = 4 keeps only its first block in 3D; the paper's z = 12 folds its z = 3 block and last conv."""
    torch.manual_seed(2)
    neck = ImVoxelNeck(8, 16, n_z)
    random_bn(neck)
    neck.eval()
    x = torch.randn(1, 8, 9, 11, n_z)
    with torch.no_grad():
        ref = neck(x)                                               # (1, 16, 11, 9)
        fold_bn(neck)
        fn = FoldedNeck(neck, channels_last=channels_last)
        got = fn(x)
    assert len(fn.stages2d) == folded_stages and len(fn.stages3d) == 6 - folded_stages
    assert got.shape == ref.shape == (1, 16, 11, 9)
    torch.testing.assert_close(got, ref, atol=1e-4, rtol=1e-4)
    layouts = {m.fmt for m in fn.stages3d if isinstance(m, _Layout3d)}
    assert layouts <= ({torch.channels_last_3d} if channels_last else {torch.contiguous_format})


def test_the_fold_rule():
    conv = nn.Conv3d(4, 4, 3, padding=1)
    stride = nn.Conv3d(4, 4, 3, stride=(1, 1, 2), padding=1)
    assert [should_fold(conv, z) for z in (1, 2, 3, 4, 6)] == [True, True, True, False, False]
    assert [should_fold(stride, z) for z in (4, 6, 12)] == [True, False, False]


def test_folded_neck_needs_folded_batchnorms():
    with pytest.raises(ValueError, match="fold the BatchNorms"):
        FoldedNeck(ImVoxelNeck(8, 16, 4).eval())
