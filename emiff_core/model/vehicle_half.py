"""The vehicle half: what `emiff_vehicle_node` runs (docs/architecture.md#processes, docs/model.md).

Vehicle path: backbone_v + neck_v (4 levels) -> MFC_v -> mean over scales = f_veh (docs/model.md#mca-mfc-and-mfs).
Infra path (from the received f_T): FC decoder (docs/model.md#fc-feature-compressor) -> MultiScaleBlock -> MFC_i -> MFS with q = GAP(f_veh)
= f_inf (docs/model.md#mca-mfc-and-mfs). Then CCM on both (docs/model.md#ccm), point-sampling of each side into the voxel grid, fusion (docs/model.md#voxel-fusion), 3D neck,
anchor head (docs/model.md#3d-neck-head-and-losses).
Which modules run is read from the config's switches (fc, mfc, mfs, ccm, infra_scales,
bev_fusion; config.py maps the variants): EMIFF_B has P2 on both sides, no MCA/CCM/FC; veh_only no infra
path; inf_only the infra path only, scales averaged (EMIFF_Inf has no vehicle query); emiff_bev runs
one 3D neck per side and averages the BEV maps (VICFuser_BEV_MSCA_C_CCM).

Vehicle-only fallback (a deviation from the paper, which fuses with a plain mean, docs/model.md#voxel-fusion): when no infra
feature is there (`f_T=None`) or a frame's `infra_valid` is False, its infra view is removed. With
`cfg.mask_aware_fusion` the fusion is a mean over the views that see each voxel, so a vehicle-only frame
gets exactly its vehicle volume; without it the missing view counts as zeros, as the plain mean of the
official model would see it. `cfg.infra_dropout` (training only) drops the infra view of a frame at
that rate, so the fallback is trained rather than extrapolated.
"""
from __future__ import annotations

from dataclasses import dataclass

import torch
from torch import Tensor, nn

from .backbone import ResNet, stage_channels
from .ccm import CCM
from .compressor import FCDecoder
from .config import ModelConfig
from .fpn import FPN
from .head import AnchorHead, HeadOutput
from .mca import MFC, mfs
from .multiscale import MultiScaleBlock
from .neck3d import ImVoxelNeck
from .views import ViewBatch
from .voxel import fuse_volumes, sample_masked_mean, sample_mean, sample_view


@dataclass(frozen=True)
class Early:
    """Stages of a frame computed ahead of it: f_veh = vehicle_feature(img_v) (B, C, H/4, W/4), and
    infra_scales(f_T) (a list of (B, C, H/4, W/4)); None = compute it in the frame."""
    f_veh: Tensor | None = None
    infra_scales: list[Tensor] | None = None


class VehicleHalf(nn.Module):
    """forward(img_v (Tensor[B, 3, H_pad, W_pad]) | None, view_v, f_T (Tensor[B, c, h, w]) | None, view_i,
    infra_valid (Tensor[B] bool) | None) -> HeadOutput."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C = cfg.channels
        if cfg.use_vehicle:
            self.backbone = ResNet(cfg.depth, cfg.frozen_stages, cfg.norm_eval)
            self.neck = FPN(stage_channels(cfg.depth), C)
            self.mfc_v = MFC(C) if cfg.use_mca else None
        if cfg.use_infra:
            self.decoder = FCDecoder(C, cfg.fc_channels, cfg.fc_layers) if cfg.use_fc else None
            self.ms_block = MultiScaleBlock(C) if cfg.use_ms_block else None
            self.mfc_i = MFC(C) if cfg.use_ms_block else None
        self.ccm = CCM(C, cfg.ccm_mid_channels) if cfg.use_ccm else None   # one module, both cameras (docs/model.md#ccm)
        self.neck3d = ImVoxelNeck(C, cfg.neck_channels, cfg.n_voxels[2])
        # EMIFF_BEV: the infra volume gets its own 3D neck (neck_3d_i); neck3d is the vehicle's (neck_3d_v)
        self.neck3d_i = ImVoxelNeck(C, cfg.neck_channels, cfg.n_voxels[2]) if cfg.bev_fusion else None
        self.head = AnchorHead(cfg)

    def vehicle_feature(self, img_v: Tensor) -> Tensor:
        """(B, 3, H, W) -> f_veh (B, C, H/4, W/4): mean over scales of MFC_v (docs/model.md#mca-mfc-and-mfs), or P2 for EMIFF_B."""
        feats = self.backbone(img_v)
        if self.mfc_v is None:
            return self.neck(feats, p2_only=True)                               # (B, C, H/4, W/4)
        return torch.stack(self.mfc_v(self.neck(feats)), 0).mean(0)  # (B, C, H/4, W/4)

    def infra_scales(self, f_T: Tensor) -> list[Tensor]:
        """f_T (B, c, h, w) -> the infra scales before MFS: decode, rebuild scales, MFC_i (4 x (B, C, H/4, W/4)),
        or [decoded f_T] without MCA. Needs no vehicle input: a node runs it as soon as the feature arrives."""
        x = f_T if self.decoder is None else self.decoder(f_T)       # (B, C, H/4, W/4)
        return [x] if self.mfc_i is None else self.mfc_i(self.ms_block(x))

    def infra_feature(self, f_T: Tensor | None, f_veh: Tensor | None, scales: list[Tensor] | None = None) -> Tensor:
        """f_T (B, c, h, w) -> f_inf (B, C, H/4, W/4): infra_scales (or the given `scales` of this f_T), then MFS
        (docs/model.md#fc-feature-compressor, docs/model.md#mca-mfc-and-mfs)."""
        hats = self.infra_scales(f_T) if scales is None else scales
        if self.mfc_i is None:
            return hats[0]
        if f_veh is None or not self.cfg.use_mfs:                    # inf_only / mfs off: mean over scales
            return torch.stack(hats, 0).mean(0)
        return mfs(f_veh, hats)

    def _valid(self, infra_valid: Tensor | None, B: int, device: torch.device) -> Tensor:
        """(B,) bool: frames whose infra view is used; infra_dropout applies in training only."""
        if infra_valid is None:
            valid = torch.ones(B, dtype=torch.bool, device=device)
        else:
            valid = infra_valid.to(device, torch.bool)
        if valid.shape != (B,):
            raise ValueError(f"infra_valid: expected shape ({B},), got {tuple(valid.shape)}")
        if self.training and self.cfg.infra_dropout > 0 and self.cfg.use_vehicle:
            valid = valid & (torch.rand(B, device=device) >= self.cfg.infra_dropout)
        return valid

    def features(self, img_v: Tensor | None, view_v: ViewBatch | None, f_T: Tensor | None,
                 view_i: ViewBatch | None, early: "Early | None" = None) -> tuple[Tensor | None, Tensor | None]:
        """The two image features after CCM (each (B, C, H/4, W/4), or None for a side that is absent).
        early: stages already computed for these inputs (a node computes them while it waits), same numbers."""
        early = early or Early()
        cfg = self.cfg
        if cfg.use_vehicle and (img_v is None or view_v is None):
            raise ValueError(f"variant {cfg.variant!r}: img_v and view_v are required")
        if not cfg.use_vehicle and f_T is None:
            raise ValueError("variant 'inf_only': f_T is required")
        if f_T is not None and cfg.use_infra and view_i is None:
            raise ValueError("f_T given without view_i (the infrastructure camera)")
        f_veh = None
        if cfg.use_vehicle:
            f_veh = self.vehicle_feature(img_v) if early.f_veh is None else early.f_veh
        f_inf = self.infra_feature(f_T, f_veh, early.infra_scales) if (cfg.use_infra and f_T is not None) else None
        if self.ccm is not None:
            pairs = [(f, v) for f, v in ((f_veh, view_v), (f_inf, view_i)) if f is not None]
            outs = self.ccm([f for f, _ in pairs], [v for _, v in pairs])
            f_veh, f_inf = outs[0], (outs[1] if f_inf is not None else None)
        return f_veh, f_inf

    def fuse(self, f_veh: Tensor | None, view_v: ViewBatch | None, f_inf: Tensor | None,
             view_i: ViewBatch | None, infra_valid: Tensor | None) -> Tensor:
        """Point-sample each side and fuse (docs/model.md#voxel-fusion): (B, C, X, Y, Z); with bev_fusion the BEV map (B, C3, Y, X)."""
        if self.neck3d_i is not None:
            return self.fuse_bev(f_veh, view_v, f_inf, view_i, infra_valid)
        if (f_veh is not None and f_inf is not None and not self.cfg.mask_aware_fusion
                and f_veh.shape == f_inf.shape):   # both views in one grid_sample, the same values (voxel.py)
            keep = self._valid(infra_valid, f_inf.shape[0], f_inf.device)
            all_kept = keep.device.type != "meta" and bool(keep.all())   # the meta device (emiff model) has no values
            return sample_mean([f_veh, f_inf], [view_v, view_i], self.cfg, 2, None if all_kept else keep)
        if self.cfg.mask_aware_fusion:   # the mean over the views that see each voxel, in one pass (voxel.py)
            pairs = [(f, v) for f, v in ((f_veh, view_v), (f_inf, view_i)) if f is not None]
            keep = self._valid(infra_valid, f_inf.shape[0], f_inf.device) if len(pairs) == 2 else None
            return sample_masked_mean([f for f, _ in pairs], [v for _, v in pairs], self.cfg, keep)
        vols, masks = [], []
        if f_veh is not None:
            vol, mask = sample_view(f_veh, view_v, self.cfg)         # (B, C, X, Y, Z), (B, 1, X, Y, Z)
            vols.append(vol)
            masks.append(mask)
        if f_inf is not None:
            vol, mask = sample_view(f_inf, view_i, self.cfg)
            if f_veh is not None:
                keep = self._valid(infra_valid, vol.shape[0], vol.device).to(vol.dtype)[:, None, None, None, None]
                vol = vol * keep
            vols.append(vol)
            masks.append(mask)
        # plain mean (mask-aware fusion returned above): a missing infra view still counts as a (zero) view,
        # as in training
        n_views = 2 if (self.cfg.use_infra and self.cfg.use_vehicle) else 1
        return fuse_volumes(vols, masks, mask_aware=False, n_views=n_views)

    def fuse_bev(self, f_veh: Tensor, view_v: ViewBatch, f_inf: Tensor | None, view_i: ViewBatch | None,
                 infra_valid: Tensor | None) -> Tensor:
        """EMIFF_BEV: each side's volume through its own 3D neck, the BEV maps averaged -> (B, C3, Y, X).
        A missing infra view counts as a zero map (plain mean), or is left out with mask_aware_fusion."""
        bev = self.neck3d(sample_view(f_veh, view_v, self.cfg)[0])             # (B, C3, Y, X)
        if f_inf is None:
            return bev if self.cfg.mask_aware_fusion else bev / 2
        bev_i = self.neck3d_i(sample_view(f_inf, view_i, self.cfg)[0])         # (B, C3, Y, X)
        keep = self._valid(infra_valid, bev.shape[0], bev.device).to(bev.dtype)[:, None, None, None]
        den = (1 + keep) if self.cfg.mask_aware_fusion else 2.0
        return (bev + keep * bev_i) / den

    def forward(self, img_v: Tensor | None, view_v: ViewBatch | None, f_T: Tensor | None = None,
                view_i: ViewBatch | None = None, infra_valid: Tensor | None = None,
                early: "Early | None" = None) -> HeadOutput:
        f_veh, f_inf = self.features(img_v, view_v, f_T, view_i, early)
        fused = self.fuse(f_veh, view_v, f_inf, view_i, infra_valid)  # (B, C, X, Y, Z) or BEV
        if self.neck3d_i is None:
            fused = self.neck3d(fused)                                 # BEV (B, C3, Y, X)
        return self.head(fused)

    @torch.no_grad()
    def predict(self, img_v: Tensor | None, view_v: ViewBatch | None, f_T: Tensor | None = None,
                view_i: ViewBatch | None = None, infra_valid: Tensor | None = None, early: "Early | None" = None):
        """Boxes per frame (list of Detections) in vehicle_lidar, after rotated NMS (docs/model.md#3d-neck-head-and-losses)."""
        return self.head.predict(self.forward(img_v, view_v, f_T, view_i, infra_valid, early))
