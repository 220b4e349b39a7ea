"""ResNet 18/34/50/101 image backbone (docs/model.md#backbones-and-fpn).

mmdet ResNet in 'pytorch' style (the stride sits on the 3x3 conv of a bottleneck), four stages,
out_indices (0, 1, 2, 3): strides 4/8/16/32. The stem and layer1 are frozen (`frozen_stages=1`,
requires_grad False) and every BatchNorm stays in eval mode with frozen affine parameters
(`norm_eval=True`, BN requires_grad False), also while the rest of the model trains: `train()` is
overridden. Module names follow torchvision, so an ImageNet state dict loads as it is.

No weights are downloaded. The paper starts both backbones from `torchvision://resnet50` (ImageNet);
a paper user passes such a state dict file to `load_backbone_weights`.
"""
from __future__ import annotations

from pathlib import Path

import torch
from torch import Tensor, nn

# depth -> (block kind, blocks per stage)
_LAYOUT = {18: ("basic", (2, 2, 2, 2)), 34: ("basic", (3, 4, 6, 3)),
           50: ("bottleneck", (3, 4, 6, 3)), 101: ("bottleneck", (3, 4, 23, 3))}


def stage_channels(depth: int) -> tuple[int, int, int, int]:
    """Output channels of the four stages: the FPN's in_channels (docs/model.md#backbones-and-fpn: [256, 512, 1024, 2048] for R50)."""
    if depth not in _LAYOUT:
        raise ValueError(f"ResNet depth {depth}: expected one of {sorted(_LAYOUT)}")
    mult = 4 if _LAYOUT[depth][0] == "bottleneck" else 1
    return tuple(64 * 2 ** i * mult for i in range(4))


class BasicBlock(nn.Module):
    expansion = 1

    def __init__(self, c_in: int, planes: int, stride: int, downsample: nn.Module | None):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, planes, 3, stride, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, 1, 1, bias=False)
        self.bn2 = nn.BatchNorm2d(planes)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        return self.relu(self.bn2(self.conv2(y)) + idt)


class Bottleneck(nn.Module):
    expansion = 4

    def __init__(self, c_in: int, planes: int, stride: int, downsample: nn.Module | None):
        super().__init__()
        self.conv1 = nn.Conv2d(c_in, planes, 1, bias=False)
        self.bn1 = nn.BatchNorm2d(planes)
        self.conv2 = nn.Conv2d(planes, planes, 3, stride, 1, bias=False)  # 'pytorch' style: stride here
        self.bn2 = nn.BatchNorm2d(planes)
        self.conv3 = nn.Conv2d(planes, planes * 4, 1, bias=False)
        self.bn3 = nn.BatchNorm2d(planes * 4)
        self.relu = nn.ReLU(inplace=True)
        self.downsample = downsample

    def forward(self, x: Tensor) -> Tensor:
        idt = x if self.downsample is None else self.downsample(x)
        y = self.relu(self.bn1(self.conv1(x)))
        y = self.relu(self.bn2(self.conv2(y)))
        return self.relu(self.bn3(self.conv3(y)) + idt)


class ResNet(nn.Module):
    """forward(img (Tensor[B, 3, H, W])) -> 4 maps (Tensor[B, c_l, H/2^(l+2), W/2^(l+2)]), l = 0..3."""

    def __init__(self, depth: int = 50, frozen_stages: int = 1, norm_eval: bool = True):
        super().__init__()
        self.norm_eval = norm_eval
        kind, blocks = _LAYOUT[depth] if depth in _LAYOUT else (None, None)
        if kind is None:
            raise ValueError(f"ResNet depth {depth}: expected one of {sorted(_LAYOUT)}")
        block = Bottleneck if kind == "bottleneck" else BasicBlock
        self.depth, self.frozen_stages = depth, frozen_stages
        self.conv1 = nn.Conv2d(3, 64, 7, 2, 3, bias=False)
        self.bn1 = nn.BatchNorm2d(64)
        self.relu = nn.ReLU(inplace=True)
        self.maxpool = nn.MaxPool2d(3, 2, 1)
        c_in = 64
        for i, n in enumerate(blocks):
            planes, stride = 64 * 2 ** i, 1 if i == 0 else 2
            layers = []
            for j in range(n):
                ds = None
                if j == 0 and (stride != 1 or c_in != planes * block.expansion):
                    ds = nn.Sequential(nn.Conv2d(c_in, planes * block.expansion, 1, stride, bias=False),
                                       nn.BatchNorm2d(planes * block.expansion))
                layers.append(block(c_in, planes, stride if j == 0 else 1, ds))
                c_in = planes * block.expansion
            setattr(self, f"layer{i + 1}", nn.Sequential(*layers))
        self._init_weights()
        self._freeze()

    def _init_weights(self) -> None:
        for m in self.modules():
            if isinstance(m, nn.Conv2d):
                nn.init.kaiming_normal_(m.weight, mode="fan_out", nonlinearity="relu")

    def _freeze(self) -> None:
        """docs/model.md#backbones-and-fpn: frozen_stages=1 freezes the stem and layer1; BN affine params never train (requires_grad False).

        As in mmdet, frozen_stages=0 freezes only the stem and -1 nothing; norm_eval=False lets every BN train
        (statistics and affine): that is for backbones trained from scratch (no ImageNet weights), where frozen
        identity BNs and a frozen random stem would leave the network un-normalised.
        """
        frozen = [] if self.frozen_stages < 0 else [self.conv1, self.bn1]
        frozen += [getattr(self, f"layer{i}") for i in range(1, self.frozen_stages + 1)]
        for mod in frozen:
            for p in mod.parameters():
                p.requires_grad_(False)
        if not self.norm_eval:
            return
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                for p in m.parameters():
                    p.requires_grad_(False)

    def train(self, mode: bool = True) -> "ResNet":
        """norm_eval=True (docs/model.md#backbones-and-fpn): every BN keeps using its running statistics, also in training."""
        super().train(mode)
        if not self.norm_eval:
            return self
        for m in self.modules():
            if isinstance(m, nn.BatchNorm2d):
                m.eval()
        return self

    def forward(self, img: Tensor) -> list[Tensor]:
        x = self.maxpool(self.relu(self.bn1(self.conv1(img))))    # (B, 64, H/4, W/4)
        outs = []
        for i in range(1, 5):
            x = getattr(self, f"layer{i}")(x)                       # (B, c_i, H/2^(i+1), W/2^(i+1))
            outs.append(x)
        return outs


def load_backbone_weights(module: ResNet, path: str | Path) -> None:
    """Load a torchvision-format ResNet state dict file (e.g. an ImageNet resnet50 .pth) into `module`.

    The paper initialises both backbones from ImageNet (docs/model.md#backbones-and-fpn); this project downloads nothing, so the
    user supplies the file. Loaded with weights_only=True (no pickle code runs); the classifier `fc.*`
    is dropped; any other missing or unexpected key is an error naming the keys.
    """
    sd = torch.load(Path(path), map_location="cpu", weights_only=True)
    if not isinstance(sd, dict):
        raise ValueError(f"{path}: expected a state dict (name -> tensor), got {type(sd).__name__}")
    sd = {k: v for k, v in sd.items() if not k.startswith("fc.")}
    missing, unexpected = module.load_state_dict(sd, strict=False)
    missing = [k for k in missing if not k.endswith("num_batches_tracked")]
    if missing or unexpected:
        raise ValueError(f"{path}: not a ResNet-{module.depth} state dict: missing {missing[:5]}"
                         f"{'...' if len(missing) > 5 else ''}, unexpected {unexpected[:5]}")
    module._freeze()
