"""Model configuration as plain data: one frozen dataclass, the paper's numbers as defaults.

A preset is a short override of the defaults; a variant switches modules off as in the paper's
ablation. `resolve(preset, variant, **overrides)` is the one place both are read. The resolved config
is stored in every checkpoint (`asdict`) and rebuilt with `ModelConfig.from_dict`, which rejects
unknown keys. Sources: spec/emiff_model.md (§ numbers in the comments).
"""
from __future__ import annotations

from dataclasses import asdict, dataclass, fields, replace

VARIANTS = ("emiff", "emiff_b", "veh_only", "inf_only")


@dataclass(frozen=True)
class ModelConfig:
    preset: str = "paper"
    variant: str = "emiff"
    # -- 2D part (§2): ResNet + FPN per side, separate weights
    depth: int = 50                      # ResNet depth: 18, 34, 50, 101
    frozen_stages: int = 1               # stem + layer1 frozen (§2); 0: stem only, -1: nothing (mmdet's meaning)
    norm_eval: bool = True               # every backbone BN in eval mode with frozen affine params (§2)
    channels: int = 64                   # FPN output channels C (`_dim_`)
    # -- input (§1): test resize keeps the aspect ratio to fit (W, H), then pads bottom/right
    image_size: tuple[int, int] = (960, 540)
    train_scales: tuple[tuple[int, int], tuple[int, int]] = ((912, 513), (1008, 567))  # 'range' mode
    pad_divisor: int = 32
    # -- FC (§3): c = channels / ccr channels, spatial down layers alpha = log4(scr)
    ccr: int = 64
    scr: int = 4
    # -- CCM (§5)
    ccm_mid_channels: int = 64
    # -- voxel grid (§6), in vehicle_lidar: x has n_voxels[0] bins over [x0, x1], and so on
    point_cloud_range: tuple[float, float, float, float, float, float] = (0.0, -39.68, -3.08, 92.16, 39.68, 0.76)
    n_voxels: tuple[int, int, int] = (248, 288, 12)   # (X, Y, Z): the official code's swapped counts (§6, §12)
    # -- 3D neck (§7): OutdoorImVoxelNeck(channels -> neck_channels); z must reach 1 after 2 stride-2 convs
    neck_channels: int = 256
    # -- head (§7)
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
    # -- fusion. The paper fuses with a plain mean (§6), which halves every voxel only one camera sees and
    # leaves the vehicle half without a principled input when no infrastructure feature arrives. With
    # mask_aware_fusion the mean runs over the views that see the voxel (in-image, in front of the camera);
    # infra_dropout drops the infrastructure view in training so the vehicle-only fallback is trained.
    mask_aware_fusion: bool = True
    infra_dropout: float = 0.1

    # ---- derived switches: read in this one place (§9)
    @property
    def use_vehicle(self) -> bool:
        return self.variant != "inf_only"

    @property
    def use_infra(self) -> bool:
        return self.variant != "veh_only"

    @property
    def use_fc(self) -> bool:
        """Feature compressor (channel + spatial) on the infrastructure side."""
        return self.variant in ("emiff", "inf_only")

    @property
    def use_mca(self) -> bool:
        """Multi-scale rebuild + MFC (DCN, UpConv) + MFS attention; EMIFF_B uses P2 only."""
        return self.variant != "emiff_b"

    @property
    def use_ccm(self) -> bool:
        """Camera-aware channel masking: only the full model (EMIFF_Veh/Inf have none in the code, §9)."""
        return self.variant == "emiff"

    @property
    def fc_channels(self) -> int:
        return self.channels // self.ccr

    @property
    def fc_layers(self) -> int:
        """alpha = log4(SCR)."""
        a, s = 0, self.scr
        while s > 1:
            s //= 4
            a += 1
        return a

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

    def to_dict(self) -> dict:
        return asdict(self)

    @classmethod
    def from_dict(cls, d: dict) -> "ModelConfig":
        names = {f.name for f in fields(cls)}
        unknown = sorted(set(d) - names)
        if unknown:
            raise ValueError(f"unknown model config keys {unknown}; known: {sorted(names)}")
        return cls(**{k: tuple(map(lambda x: tuple(x) if isinstance(x, list) else x, v))
                      if isinstance(v, list) else v for k, v in d.items()})


# Presets: short overrides of the paper defaults. Copy one and edit it to make your own.
PRESETS: dict[str, dict] = {
    "paper": {},
    # Same architecture, smaller: R18 and C=32 (the FC still sends c=1 channel, CCR 32); images at 1/6 of
    # DAIR's 1920x1080 (320x180, padded 320x192), train scales +-5% as in the paper's 'range' (§1); a
    # 93x108x4 grid over the paper's range (0.99 x 0.73 x 0.96 m cells; z 4 -> 2 -> 1, so the neck's last conv
    # has kz=1) and a 32-channel BEV. The BEV cell is fine enough that every car's best anchor reaches the
    # assigner's min_pos_iou 0.45 (a 62x72 grid left many cars without a positive anchor), at ~2.2 s per
    # batch-2 training step on 2 idle cores (62x72: ~1.8 s). `emiff model --preset lite` prints the MACs.
    # The backbones train from scratch here (no ImageNet weights are downloaded), so nothing is frozen and
    # the backbone BNs train (frozen_stages=-1, norm_eval=False); the paper freezes a pretrained stem (§2).
    "lite": dict(depth=18, frozen_stages=-1, norm_eval=False, channels=32,
                 image_size=(320, 180), train_scales=((304, 171), (336, 189)),
                 n_voxels=(93, 108, 4), neck_channels=32, ccm_mid_channels=32, ccr=32),
    # Seconds per step: tests and CI. About 2 GMACs a frame. Its 3 m cells are too coarse for most cars to
    # get a positive anchor; tests that need positives place the box on an anchor.
    "tiny": dict(depth=18, channels=16, image_size=(192, 108), train_scales=((184, 104), (200, 112)),
                 n_voxels=(31, 36, 4), neck_channels=32, ccm_mid_channels=16, ccr=16),
}


def resolve(preset: str = "paper", variant: str = "emiff", **overrides) -> ModelConfig:
    """The config of `preset` with `variant` and any field overrides (unknown keys are rejected)."""
    if preset not in PRESETS:
        raise ValueError(f"preset {preset!r}: expected one of {', '.join(PRESETS)}")
    d = {"preset": preset, "variant": variant, **PRESETS[preset], **overrides}
    return ModelConfig.from_dict(d)
