"""The infrastructure half: what `emiff_infra_node` runs (ARCHITECTURE.md §1).

backbone_i (ResNet) -> neck_i P2 only (spec/emiff_model.md §2) -> FC encoder (§3). Its output f_T is the
tensor that crosses the link: (B, c, H/4/2^alpha, W/4/2^alpha), c = C/CCR; [1, 1, 68, 120] = 32,640 B
fp32 for the paper preset. Variants without FC (EMIFF_B, §9) send P2 itself, (B, C, H/4, W/4).
It shares no module object with the vehicle half.
"""
from __future__ import annotations

from torch import Tensor, nn

from .backbone import ResNet, stage_channels
from .compressor import FCEncoder
from .config import ModelConfig
from .fpn import FPN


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

    def forward(self, img_i: Tensor) -> Tensor:
        if img_i.dim() != 4 or img_i.shape[1] != 3:
            raise ValueError(f"InfraHalf: expected img_i (B, 3, H, W), got {tuple(img_i.shape)}")
        p2 = self.neck(self.backbone(img_i), p2_only=True)        # (B, C, H/4, W/4)
        return p2 if self.encoder is None else self.encoder(p2)   # (B, c, H/4/2^a, W/4/2^a)

