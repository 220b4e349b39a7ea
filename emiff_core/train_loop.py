"""Pieces of `emiff train` that do not depend on the process layout: model, loss, optimizer, LR
milestones, the progress line. The epoch loop, DDP and checkpoints are in train.py."""
from __future__ import annotations

import sys
import time

import torch
from torch import Tensor, nn

from emiff_core.model.config import ModelConfig
from emiff_core.model.detector import EmiffDetector

OFFICIAL_EPOCHS = 12
OFFICIAL_MILESTONES = (8, 11)  # step LR x0.1 at the start of these epochs (docs/model.md#input-and-schedule)


def make_model(cfg: ModelConfig, wire: str | None = None) -> EmiffDetector:
    return EmiffDetector(cfg, wire=wire)


def milestones(epochs: int) -> list[int]:
    """The official [8, 11] of 12 epochs, as fractions of `epochs` (at least epoch 1)."""
    return [max(1, round(m * epochs / OFFICIAL_EPOCHS)) for m in OFFICIAL_MILESTONES]


def make_optimizer(model: nn.Module, lr: float, weight_decay: float, backbone_lr_mult: float,
                   dcn_offset_lr_mult: float = 1.0) -> torch.optim.AdamW:
    """AdamW; parameters whose name contains 'backbone' get lr x backbone_lr_mult (mmcv custom_keys,
    decay_mult 1.0: every parameter, biases and norms included, keeps weight decay, docs/model.md#input-and-schedule). The offset convs of
    the DCNs (`...dcn.conv_offset.*`) get lr x dcn_offset_lr_mult (mmcv's `dcn_offset_lr_mult`; the official
    config leaves it at 1). Frozen parameters are left out."""
    backbone, offsets, rest = [], [], []
    for name, p in model.named_parameters():
        if not p.requires_grad:
            continue
        if "backbone" in name:
            backbone.append(p)
        elif ".conv_offset." in name:
            offsets.append(p)
        else:
            rest.append(p)
    groups = [{"params": rest, "lr": lr, "name": "default"},
              {"params": backbone, "lr": lr * backbone_lr_mult, "name": "backbone"},
              {"params": offsets, "lr": lr * dcn_offset_lr_mult, "name": "dcn_offset"}]
    return torch.optim.AdamW([g for g in groups if g["params"]], lr=lr, weight_decay=weight_decay)


def forward_loss(ddp: nn.Module, model: EmiffDetector, batch) -> dict[str, Tensor]:
    """Forward through the (possibly DDP-wrapped) model, then the head loss; adds 'loss' = the sum."""
    out = ddp(batch)
    losses = model.loss(out, batch.gt_boxes)
    losses["loss"] = sum(losses.values())
    return losses


class Progress:
    """A one-line progress bar on stderr: redrawn in place on a terminal, one line every `every` steps otherwise."""

    def __init__(self, total: int, start: int, every: int = 10, stream=None):
        self.total, self.start, self.every = total, start, max(1, every)
        self.stream = stream or sys.stderr
        self.tty = self.stream.isatty()
        self.t0 = time.perf_counter()

    def update(self, step: int, epoch: int, rec: dict) -> None:
        if not self.tty and step % self.every and step != self.total:
            return
        done = step - self.start
        rate = (time.perf_counter() - self.t0) / max(done, 1)
        eta = rate * (self.total - step)
        frac = step / max(self.total, 1)
        bar = "#" * int(20 * frac) + "." * (20 - int(20 * frac))
        line = (f"[{bar}] step {step}/{self.total} ep {epoch + 1} loss {rec['loss']:.4f} "
                f"lr {rec['lr']:.2e} |g| {rec['grad_norm']:.2f} {rate:.2f}s/it eta {eta / 60:.1f}min")
        self.stream.write(("\r" + line) if self.tty else line + "\n")
        self.stream.flush()

    def close(self) -> None:
        if self.tty:
            self.stream.write("\n")
            self.stream.flush()
