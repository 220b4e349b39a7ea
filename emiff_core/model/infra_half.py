"""The infrastructure half: what `emiff_infra_node` runs (docs/architecture.md#processes).

backbone_i (ResNet) -> neck_i P2 only (docs/model.md#backbones-and-fpn) -> FC encoder (docs/model.md#fc-feature-compressor). Its output f_T is the
tensor that crosses the link: (B, c, H/4/2^alpha, W/4/2^alpha), c = C/CCR; [1, 1, 68, 120] = 32,640 B
fp32 for the paper preset. Variants without FC (EMIFF_B, docs/model.md#variants) send P2 itself, (B, C, H/4, W/4).
With `infra_scales='fpn'` (emiff_ccm = VICFuser_Voxel_MS_CCM) the infra runs MFC_i on its 4 FPN levels and
sends their mean (B, C, H/4, W/4): the official model averages them anyway, so the split is exact.
It shares no module object with the vehicle half.
"""
from __future__ import annotations

import torch
from torch import Tensor, nn

from .backbone import ResNet, stage_channels
from .compressor import FCEncoder
from .config import ModelConfig
from .fpn import FPN
from .mca import MFC


class InfraHalf(nn.Module):
    """forward(img_i (Tensor[B, 3, H_pad, W_pad]), normalised and padded) -> f_T (Tensor[B, c, h, w])."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        if not cfg.use_infra:
            raise ValueError(f"variant {cfg.variant!r} has no infrastructure path; InfraHalf is not used")
        self.cfg = cfg
        self.backbone = ResNet(cfg.depth, cfg.frozen_stages, cfg.norm_eval)
        self.neck = FPN(stage_channels(cfg.depth), cfg.channels)
        self.encoder = FCEncoder(cfg.channels, cfg.fc_channels, cfg.fc_layers) if cfg.use_fc else None
        self.mfc = MFC(cfg.channels) if cfg.infra_mfc_on_infra else None

    def forward(self, img_i: Tensor) -> Tensor:
        if img_i.dim() != 4 or img_i.shape[1] != 3:
            raise ValueError(f"InfraHalf: expected img_i (B, 3, H, W), got {tuple(img_i.shape)}")
        if self.mfc is not None:                                  # 4 levels -> MFC_i -> mean (B, C, H/4, W/4)
            return torch.stack(self.mfc(self.neck(self.backbone(img_i))), 0).mean(0)
        p2 = self.neck(self.backbone(img_i), p2_only=True)        # (B, C, H/4, W/4)
        return p2 if self.encoder is None else self.encoder(p2)   # (B, c, H/4/2^a, W/4/2^a)

