"""Model configuration as plain data: one frozen dataclass, the paper's numbers as defaults.

A preset is a short override of the defaults; a variant switches modules off as in the paper's
ablation. `resolve(preset, variant, **overrides)` is the one place both are read. The resolved config
is stored in every checkpoint (`asdict`) and rebuilt with `ModelConfig.from_dict`, which rejects
unknown keys. Sources: docs/model.md (the sections named in the comments).

Module switches (`fc`, `mfc`, `mfs`, `ccm`, `infra_scales`, `bev_fusion`) are plain fields: a variant is a
named set of them (VARIANT_SWITCHES, the paper's ablation rows mapped to the official detectors in
docs/experiments.md), and `--set mfs=false` etc. overrides one. Checkpoints written before the switches
existed get their variant's switches when loaded.
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields

# variant -> module switches. Official detector (Bosszhe/EMIFF, mmdet3d/models/detectors/...) in the comment;
# "?" marks a mapping the official code leaves uncertain (docs/experiments.md says why).
_OFF = dict(fc=False, mfc=False, mfs=False, ccm=False, infra_scales="rebuild", bev_fusion=False)
VARIANT_SWITCHES: dict[str, dict] = {
    "emiff": dict(_OFF, fc=True, mfc=True, mfs=True, ccm=True),          # VICFuser_Voxel_MSCA_C_CCM (= VIMI)
    "emiff_b": dict(_OFF),                                               # VICFuser_Voxel: P2 only, mean
    "emiff_ccm": dict(_OFF, mfc=True, ccm=True, infra_scales="fpn"),     # VICFuser_Voxel_MS_CCM (likely)
    "emiff_mca": dict(_OFF, mfc=True, mfs=True),                         # VICFuser_Voxel_MSCA
    "emiff_mca_ccm": dict(_OFF, mfc=True, mfs=True, ccm=True),           # ? the full model without FC
    "emiff_bev": dict(_OFF, fc=True, mfc=True, mfs=True, ccm=True, bev_fusion=True),  # VICFuser_BEV_MSCA_C_CCM
    "veh_only": dict(_OFF, mfc=True),                                    # ImVoxelNet_Veh (EMIFF_Veh, no CCM)
    "inf_only": dict(_OFF, fc=True, mfc=True),                           # ImVoxelNet_Inf (EMIFF_Inf, no CCM)
}
VARIANTS = tuple(VARIANT_SWITCHES)
SWITCHES = tuple(_OFF)
INFRA_SCALES = ("rebuild", "fpn")


def _log4(scr: int) -> int:
    """Number of x4 steps to reach scr (rounded up); the config checks that 4**result == scr."""
    a = 0
    while scr > 4 ** a:
        a += 1
    return a


@dataclass(frozen=True)
class ModelConfig:
    preset: str = "paper"
    variant: str = "emiff"
    # -- 2D part (docs/model.md#backbones-and-fpn): ResNet + FPN per side, separate weights
    depth: int = 50                      # ResNet depth: 18, 34, 50, 101
    frozen_stages: int = 1               # stem + layer1 frozen (docs/model.md#backbones-and-fpn); 0: stem only, -1: nothing (mmdet's meaning)
    norm_eval: bool = True               # every backbone BN in eval mode with frozen affine params (docs/model.md#backbones-and-fpn)
    channels: int = 64                   # FPN output channels C (`_dim_`)
    # -- input (docs/model.md#input-and-schedule): test resize keeps the aspect ratio to fit (W, H), then pads bottom/right
    image_size: tuple[int, int] = (960, 540)
    train_scales: tuple[tuple[int, int], tuple[int, int]] = ((912, 513), (1008, 567))  # 'range' mode
    pad_divisor: int = 32
    # -- FC (docs/model.md#fc-feature-compressor): c = channels / ccr channels, spatial down layers alpha = log4(scr)
    ccr: int = 64
    scr: int = 4
    # -- CCM (docs/model.md#ccm)
    ccm_mid_channels: int = 64
    # -- voxel grid (docs/model.md#voxel-fusion), in vehicle_lidar: x has n_voxels[0] bins over [x0, x1], and so on
    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -39.68, -3.08, 92.16, 39.68, 0.76)
    n_voxels: tuple[int, int, int] = (248, 288, 12)   # (X, Y, Z): the official code's swapped counts (docs/model.md#voxel-fusion, docs/model.md#quirks-kept-on-purpose)
    # -- 3D neck (docs/model.md#3d-neck-head-and-losses): OutdoorImVoxelNeck(channels -> neck_channels); z must reach 1 after 2 stride-2 convs
    neck_channels: int = 256
    # -- head (docs/model.md#3d-neck-head-and-losses)
    anchor_size: tuple[float, float, float] = (3.9, 1.6, 1.56)   # (l, w, h) in our layout (x_size=l, yaw=θ)
    anchor_bottom_z: float = -1.78
    anchor_rotations: tuple[float, ...] = (0.0, 1.57)
    pos_iou_thr: float = 0.6
    neg_iou_thr: float = 0.45
    min_pos_iou: float = 0.45
    nms_pre: int = 100
    score_thr: float = 0.1
    nms_thr: float = 0.01
    max_num: int = 50
    # -- fusion. The paper fuses with a plain mean (docs/model.md#voxel-fusion), which halves every voxel only one camera sees and
    # leaves the vehicle half without a principled input when no infrastructure feature arrives. With
    # mask_aware_fusion the mean runs over the views that see the voxel (in-image, in front of the camera);
    # infra_dropout drops the infrastructure view in training so the vehicle-only fallback is trained.
    # The defaults are the paper's (plain mean, no dropout); the lite and paper_fallback presets turn them on.
    mask_aware_fusion: bool = False
    infra_dropout: float = 0.0
    # -- module switches (the ablation). Defaults: the full model; a variant sets all of them.
    fc: bool = True                      # feature compressor FC on the infrastructure side
    mfc: bool = True                     # MFC: DCN + UpConv per scale, both sides ; off = P2 only
    mfs: bool = True                     # MFS: scale attention with the vehicle query; off = mean over scales
    ccm: bool = True                     # camera-aware channel masking (CCM)
    # where the infra's 4 scales come from when mfc is on: "rebuild" = the vehicle rebuilds them from the
    # received stride-4 map (MultiScaleBlock); "fpn" = the infra node runs MFC_i on its 4 FPN levels and
    # sends their mean (VICFuser_Voxel_MS_CCM; needs fc and mfs off)
    infra_scales: str = "rebuild"
    bev_fusion: bool = False             # EMIFF_BEV: one 3D neck per side, BEV maps averaged (not the voxels)

    # ---- derived switches: read in this one place (docs/model.md#variants)
    @property
    def use_vehicle(self) -> bool:
        return self.variant != "inf_only"

    @property
    def use_infra(self) -> bool:
        return self.variant != "veh_only"

    @property
    def use_fc(self) -> bool:
        """Feature compressor (channel + spatial) on the infrastructure side."""
        return self.fc and self.use_infra

    @property
    def use_mca(self) -> bool:
        """MFC on the scales of each side (the MFS attention is `use_mfs`); off: P2 only, as EMIFF_B."""
        return self.mfc

    @property
    def use_mfs(self) -> bool:
        """Scale attention on the infra scales; needs a vehicle query (inf_only averages the scales)."""
        return self.mfs and self.mfc and self.use_vehicle and self.use_infra

    @property
    def use_ms_block(self) -> bool:
        """The vehicle rebuilds the infra scales from the received map (MultiScaleBlock)."""
        return self.mfc and self.use_infra and self.infra_scales == "rebuild"

    @property
    def infra_mfc_on_infra(self) -> bool:
        """The infra node runs MFC_i on its 4 FPN levels and sends the mean (infra_scales='fpn')."""
        return self.mfc and self.use_infra and self.infra_scales == "fpn"

    @property
    def use_ccm(self) -> bool:
        """Camera-aware channel masking (EMIFF_Veh/Inf have none in the official code)."""
        return self.ccm

    @property
    def feature_stride(self) -> int:
        """Stride of f_T versus the padded image: 4 (P2), times 2^alpha with FC."""
        return 4 * (2 ** self.fc_layers if self.use_fc else 1)

    @property
    def fc_channels(self) -> int:
        return self.channels // self.ccr

    @property
    def fc_layers(self) -> int:
        """alpha = log4(SCR)."""
        return _log4(self.scr)

    def __post_init__(self) -> None:
        if self.variant not in VARIANTS:
            raise ValueError(f"variant {self.variant!r}: expected one of {', '.join(VARIANTS)}")
        if not -1 <= self.frozen_stages <= 4:
            raise ValueError(f"frozen_stages {self.frozen_stages}: expected -1 (nothing) to 4 (all stages)")
        if self.depth not in (18, 34, 50, 101):
            raise ValueError(f"depth {self.depth}: expected 18, 34, 50 or 101")
        if self.channels % self.ccr:
            raise ValueError(f"ccr {self.ccr} must divide channels {self.channels}")
        if self.scr < 1 or 4 ** self.fc_layers != self.scr:
            raise ValueError(f"scr {self.scr}: expected a power of 4 (1, 4, 16, 64, 256)")
        need = max(32, self.feature_stride)            # MFC's x8 upsampling of P5, and FC's 2^alpha halvings
        if self.pad_divisor % need:
            raise ValueError(f"pad_divisor {self.pad_divisor}: scr {self.scr} needs a multiple of {need} "
                             f"(--set pad_divisor={need}); leave pad_divisor unset and resolve() picks it")
        if self.infra_scales not in INFRA_SCALES:
            raise ValueError(f"infra_scales {self.infra_scales!r}: expected one of {', '.join(INFRA_SCALES)}")
        if self.infra_scales == "fpn" and (self.fc or self.mfs):
            raise ValueError("infra_scales 'fpn' sends the mean of the infra scales: it needs fc=false and mfs=false")
        if self.ccm and not (self.use_vehicle and self.use_infra):
            raise ValueError(f"variant {self.variant!r}: ccm needs both cameras (set ccm=false)")
        if self.bev_fusion and not (self.use_vehicle and self.use_infra):
            raise ValueError(f"variant {self.variant!r}: bev_fusion needs both cameras")

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model config keys {unknown}; known: {sorted(names)}")
        if not any(k in d for k in SWITCHES):      # a checkpoint from before the switches: its variant's
            d = {**VARIANT_SWITCHES.get(d.get("variant", "emiff"), {}), **d}
        return cls(**{k: tuple(map(lambda x: tuple(x) if isinstance(x, list) else x, v))
                      if isinstance(v, list) else v for k, v in d.items()})


# Presets: short overrides of the paper defaults. Copy one and edit it to make your own.
PRESETS: dict[str, dict] = {
    # The official run (vimi_960x540_12e_bs2 = VICFuser_Voxel_MSCA_C_CCM): plain mean, no infra dropout.
    "paper": {},
    # The paper's architecture with this project's two departures, for a vehicle that must keep detecting
    # when no infrastructure feature arrives: mask-aware fusion and infra dropout 0.1 in training.
    "paper_fallback": dict(mask_aware_fusion=True, infra_dropout=0.1),
    # Same architecture, smaller: R18 and C=32 (the FC still sends c=1 channel, CCR 32); images at 1/6 of
    # DAIR's 1920x1080 (320x180, padded 320x192), train scales +-5% as in the paper's 'range' (docs/model.md#input-and-schedule); a
    # 93x108x4 grid over the paper's range (0.99 x 0.73 x 0.96 m cells; z 4 -> 2 -> 1, so the neck's last conv
    # has kz=1) and a 32-channel BEV. The BEV cell is fine enough that every car's best anchor reaches the
    # assigner's min_pos_iou 0.45 (a 62x72 grid left many cars without a positive anchor), at ~2.2 s per
    # batch-2 training step on 2 idle cores (62x72: ~1.8 s). `emiff model --preset lite` prints the MACs.
    # The backbones train from scratch here (no ImageNet weights are downloaded), so nothing is frozen and
    # the backbone BNs train (frozen_stages=-1, norm_eval=False); the paper freezes a pretrained stem (docs/model.md#backbones-and-fpn).
    "lite": dict(depth=18, frozen_stages=-1, norm_eval=False, channels=32,
                 image_size=(320, 180), train_scales=((304, 171), (336, 189)),
                 n_voxels=(93, 108, 4), neck_channels=32, ccm_mid_channels=32, ccr=32,
                 mask_aware_fusion=True, infra_dropout=0.1),
    # Seconds per step: tests and CI. About 2 GMACs a frame. Its 3 m cells are too coarse for most cars to
    # get a positive anchor; tests that need positives place the box on an anchor.
    "tiny": dict(depth=18, channels=16, image_size=(192, 108), train_scales=((184, 104), (200, 112)),
                 n_voxels=(31, 36, 4), neck_channels=32, ccm_mid_channels=16, ccr=16,
                 mask_aware_fusion=True, infra_dropout=0.1),
}


def resolve(preset: str = "paper", variant: str = "emiff", **overrides) -> ModelConfig:
    """The config of `preset` with `variant`'s switches and any field overrides (unknown keys are rejected).

    Unless pad_divisor is given, it follows the compression: max(preset's, 4 * 2^alpha), so any SCR runs."""
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r}: expected one of {', '.join(PRESETS)}")
    if variant not in VARIANT_SWITCHES:
        raise ValueError(f"variant {variant!r}: expected one of {', '.join(VARIANTS)}")
    d = {"preset": preset, "variant": variant, **PRESETS[preset], **VARIANT_SWITCHES[variant], **overrides}
    if "pad_divisor" not in overrides:
        alpha = _log4(int(d.get("scr", ModelConfig.scr)))
        stride = 4 * 2 ** alpha if (d.get("fc", True) and variant != "veh_only") else 4
        d["pad_divisor"] = max(d.get("pad_divisor", ModelConfig.pad_divisor), stride)
    return ModelConfig.from_dict(d)


def parse_overrides(items: list[str]) -> dict:
    """['infra_dropout=0', 'image_size=[240,135]'] -> {'infra_dropout': 0, 'image_size': [240, 135]} (JSON values).
    `emiff train`, `emiff model` and the bench scripts read --set through this one function."""
    import json
    out = {}
    for item in items:
        key, sep, value = item.partition("=")
        try:
            if not sep or not key:
                raise ValueError
            out[key.strip()] = json.loads(value)
        except ValueError:
            raise ValueError(f"--set {item!r}: expected KEY=JSON, e.g. infra_dropout=0, mfs=false or "
                             "'image_size=[240,135]'") from None
    return out
