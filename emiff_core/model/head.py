"""Anchor3DHead (docs/model.md#3d-neck-head-and-losses): three 1x1 convs on the BEV map, training targets and losses,
and test-time decoding (top-k, score threshold, rotated BEV NMS, direction bin).

Anchor flat order is (Y, X, A) (anchors.py); the conv outputs are permuted to (B, Y, X, A, ...) to match.
"""
from __future__ import annotations

import math
from dataclasses import dataclass

import numpy as np
import torch
from torch import Tensor, nn

from emiff_core.device import full_precision
from emiff_core.model import box_coder, losses
from emiff_core.model.anchors import make_anchors, num_anchors_per_cell
from emiff_core.model.assigner import assign
from emiff_core.model.config import ModelConfig
from emiff_core.model.detections import Detections
from emiff_core.model.nms import rotated_nms

CLS_PRIOR_PROB = 0.01   # conv_cls bias init (bias_prob 0.01)
INIT_STD = 0.01


@dataclass
class HeadOutput:
    """Raw head maps: cls (B, A, Y, X) logits, reg (B, A*7, Y, X) deltas, dir (B, A*2, Y, X) logits."""
    cls: Tensor
    reg: Tensor
    dir: Tensor


@dataclass
class _Targets:
    """Per-anchor targets of one sample, M anchors, P positives."""
    labels: Tensor         # (M,) float 1 positive / 0 otherwise
    label_weights: Tensor  # (M,) float 0 for ignored anchors
    pos: Tensor            # (M,) bool
    deltas: Tensor         # (P, 7) encoded GT of the positive anchors
    dir_bins: Tensor       # (P,) long


class AnchorHead(nn.Module):
    """forward(bev: Tensor[B, C, Y, X]) -> HeadOutput; loss(out, gt_boxes) -> dict; predict(out) -> list[Detections]."""

    def __init__(self, cfg: ModelConfig):
        super().__init__()
        self.cfg = cfg
        C, A = cfg.neck_channels, num_anchors_per_cell(cfg)
        self.num_anchors = A
        self.conv_cls = nn.Conv2d(C, A, 1)
        self.conv_reg = nn.Conv2d(C, A * 7, 1)
        self.conv_dir = nn.Conv2d(C, A * 2, 1)
        # derived from the config, so not saved in checkpoints; moves with .to(device)
        self.register_buffer("anchors", make_anchors(cfg), persistent=False)   # (Y*X*A, 7)
        self.reset_parameters()

    def reset_parameters(self) -> None:
        for conv in (self.conv_cls, self.conv_reg, self.conv_dir):
            nn.init.normal_(conv.weight, std=INIT_STD)
            nn.init.zeros_(conv.bias)
        nn.init.constant_(self.conv_cls.bias, -math.log((1 - CLS_PRIOR_PROB) / CLS_PRIOR_PROB))

    def forward(self, bev: Tensor) -> HeadOutput:
        X, Y, _ = self.cfg.n_voxels
        if bev.dim() != 4 or tuple(bev.shape[2:]) != (Y, X):
            raise ValueError(f"AnchorHead: expected BEV (B, C, {Y}, {X}), got {tuple(bev.shape)}")
        return HeadOutput(self.conv_cls(bev), self.conv_reg(bev), self.conv_dir(bev))

    def _flat(self, out: HeadOutput) -> tuple[Tensor, Tensor, Tensor]:
        """-> cls (B, M), reg (B, M, 7), dir (B, M, 2), M = Y*X*A in anchor order."""
        B = out.cls.shape[0]
        cls = out.cls.permute(0, 2, 3, 1).reshape(B, -1)
        reg = out.reg.permute(0, 2, 3, 1).reshape(B, -1, 7)
        dr = out.dir.permute(0, 2, 3, 1).reshape(B, -1, 2)
        return cls, reg, dr

    @torch.no_grad()
    def targets(self, gt: Tensor) -> _Targets:
        """GT boxes (G, 7) of one sample -> its anchor targets (PseudoSampler: every anchor is used)."""
        cfg, anchors = self.cfg, self.anchors
        gt = gt.to(device=anchors.device, dtype=anchors.dtype)
        a = assign(anchors, gt, cfg.pos_iou_thr, cfg.neg_iou_thr, cfg.min_pos_iou)
        pos = a.pos
        matched = gt[a.gt_index[pos] - 1]                             # (P, 7)
        deltas = box_coder.encode(anchors[pos], matched)
        return _Targets(labels=pos.to(anchors.dtype), label_weights=(a.gt_index >= 0).to(anchors.dtype),
                        pos=pos, deltas=deltas, dir_bins=box_coder.direction_target(matched[:, 6]))

    def loss(self, out: HeadOutput, gt_boxes: list[Tensor]) -> dict[str, Tensor]:
        """gt_boxes: per sample (G_b, 7) Car boxes in our layout -> dict(loss_cls, loss_bbox, loss_dir)."""
        cls, reg, dr = self._flat(out)
        if len(gt_boxes) != cls.shape[0]:
            raise ValueError(f"AnchorHead.loss: {len(gt_boxes)} GT lists for a batch of {cls.shape[0]}")
        for b, g in enumerate(gt_boxes):
            if g.dim() != 2 or g.shape[1] != 7:
                raise ValueError(f"AnchorHead.loss: gt_boxes[{b}] has shape {tuple(g.shape)}, expected (G, 7)")
        with full_precision(cls.device):      # anchor IoU and box encoding in float32 under any autocast
            tg = [self.targets(g) for g in gt_boxes]
        # mmdet3d anchor_target_3d: num_total_pos = sum over images of max(#pos, 1)
        num_pos = float(sum(max(int(t.pos.sum()), 1) for t in tg))
        loss_cls = losses.sigmoid_focal_loss(cls.reshape(-1), torch.cat([t.labels for t in tg]),
                                             torch.cat([t.label_weights for t in tg]), num_pos)
        pos_reg = torch.cat([reg[b][t.pos] for b, t in enumerate(tg)])          # (P, 7)
        pos_dir = torch.cat([dr[b][t.pos] for b, t in enumerate(tg)])           # (P, 2)
        deltas = torch.cat([t.deltas for t in tg])
        pred_s, tgt_s = losses.add_sin_difference(pos_reg.float(), deltas)
        return {"loss_cls": loss_cls,
                "loss_bbox": losses.smooth_l1_loss(pred_s, tgt_s, num_pos),
                "loss_dir": losses.direction_loss(pos_dir, torch.cat([t.dir_bins for t in tg]), num_pos)}

    @torch.no_grad()
    def predict(self, out: HeadOutput) -> list[Detections]:
        """test_cfg (docs/model.md#3d-neck-head-and-losses): top nms_pre by score, score > score_thr, rotated NMS at nms_thr, max_num, yaw from dir."""
        cls, reg, dr = self._flat(out)
        with full_precision(cls.device):      # decoding in float32, NMS in float64, under any autocast
            return [self._predict_one(cls[b], reg[b], dr[b]) for b in range(cls.shape[0])]

    def _predict_one(self, cls: Tensor, reg: Tensor, dr: Tensor) -> Detections:
        cfg = self.cfg
        scores = cls.float().sigmoid()                                    # (M,)
        idx = torch.arange(scores.shape[0], device=scores.device)
        if 0 < cfg.nms_pre < scores.shape[0]:
            idx = scores.topk(cfg.nms_pre).indices
        idx = idx[scores[idx] > cfg.score_thr]
        if idx.numel() == 0:
            return Detections.empty()
        boxes = box_coder.decode(self.anchors[idx].float(), reg[idx].float())   # (K, 7)
        dir_bin = dr[idx].argmax(dim=-1)
        boxes_np = boxes.double().cpu().numpy()
        scores_np = scores[idx].double().cpu().numpy()
        keep = rotated_nms(boxes_np, scores_np, cfg.nms_thr)[: cfg.max_num]    # by descending score
        keep_t = torch.as_tensor(keep, device=boxes.device)
        yaw = box_coder.yaw_with_direction(boxes[keep_t, 6].double(), dir_bin[keep_t])
        boxes_np = boxes_np[keep]
        boxes_np[:, 6] = yaw.cpu().numpy()
        return Detections(boxes_np, scores_np[keep])
