"""Backbone freezing modes: the paper's (frozen stem + layer1, frozen BN in eval mode, docs/model.md#backbones-and-fpn) and the
from-scratch one the lite preset trains with (nothing frozen, BN trains)."""
from __future__ import annotations

import torch
from torch import nn

from emiff_core.model.backbone import ResNet


def _bns(m: nn.Module) -> list[nn.BatchNorm2d]:
    return [x for x in m.modules() if isinstance(x, nn.BatchNorm2d)]


def test_paper_mode_freezes_stem_layer1_and_every_bn():
    net = ResNet(18, frozen_stages=1, norm_eval=True).train()
    assert not any(p.requires_grad for p in net.conv1.parameters())
    assert not any(p.requires_grad for p in net.layer1.parameters())
    assert all(p.requires_grad for p in net.layer2[0].conv1.parameters())
    assert all(not bn.training and not bn.weight.requires_grad for bn in _bns(net))


def test_from_scratch_mode_trains_everything_and_updates_bn_statistics():
    net = ResNet(18, frozen_stages=-1, norm_eval=False).train()
    assert all(p.requires_grad for p in net.parameters())
    assert all(bn.training for bn in _bns(net))
    before = net.bn1.running_mean.clone()
    net(torch.randn(2, 3, 64, 96))
    assert not torch.equal(before, net.bn1.running_mean)      # statistics follow the data
    net.eval()
    assert all(not bn.training for bn in _bns(net))


def test_frozen_stages_zero_freezes_the_stem_only():
    net = ResNet(18, frozen_stages=0, norm_eval=False)
    assert not any(p.requires_grad for p in net.conv1.parameters())
    assert all(p.requires_grad for p in net.layer1.parameters())
