"""Anchor head (docs/model.md#3d-neck-head-and-losses): box coder, direction bins, assigner, losses, overfitting, predict."""
from __future__ import annotations

import math

import numpy as np
import pytest
import torch

from emiff_core.geometry.iou import bev_iou
from emiff_core.model import box_coder
from emiff_core.model.anchors import make_anchors
from emiff_core.model.assigner import assign, nearest_iou
from emiff_core.model.config import resolve
from emiff_core.model.detections import Detections
from emiff_core.model import losses
from emiff_core.model.head import AnchorHead, HeadOutput

CFG = resolve("tiny")     # 31 x 36 BEV cells, 2 rotations


def anchor_index(cfg, ix: int, iy: int, a: int) -> int:
    X = cfg.n_voxels[0]
    return (iy * X + ix) * len(cfg.anchor_rotations) + a


def test_anchor_layout():
    anchors = make_anchors(CFG).double()
    X, Y, _ = CFG.n_voxels
    x0, y0, _, x1, y1, _ = CFG.point_cloud_range
    l, w, h = CFG.anchor_size
    a = anchors[anchor_index(CFG, 4, 7, 1)]
    want = [x0 + 4.5 * (x1 - x0) / X, y0 + 7.5 * (y1 - y0) / Y, CFG.anchor_bottom_z + h / 2, l, w, h, 1.57]
    torch.testing.assert_close(a, torch.tensor(want, dtype=torch.float64))
    assert anchors.shape == (X * Y * 2, 7)


def test_box_coder_round_trip():
    g = torch.Generator().manual_seed(0)
    anchors = make_anchors(CFG).double()[torch.randint(0, X_Y_A(), (500,), generator=g)]
    boxes = torch.stack([anchors[:, 0] + torch.randn(500, generator=g, dtype=torch.float64) * 3,
                         anchors[:, 1] + torch.randn(500, generator=g, dtype=torch.float64) * 3,
                         torch.rand(500, generator=g, dtype=torch.float64) * 3 - 2.5,
                         torch.rand(500, generator=g, dtype=torch.float64) * 4 + 2,
                         torch.rand(500, generator=g, dtype=torch.float64) * 1.5 + 1,
                         torch.rand(500, generator=g, dtype=torch.float64) + 1,
                         torch.rand(500, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi], dim=-1)
    deltas = box_coder.encode(anchors, boxes)
    torch.testing.assert_close(box_coder.decode(anchors, deltas), boxes)
    # one target by hand: dx / diagonal, dz / ha, log size ratio, raw yaw difference
    a, b = anchors[0], boxes[0]
    d = math.hypot(a[3], a[4])
    torch.testing.assert_close(deltas[0], torch.tensor([(b[0] - a[0]) / d, (b[1] - a[1]) / d, (b[2] - a[2]) / a[5],
                                                        math.log(b[3] / a[3]), math.log(b[4] / a[4]),
                                                        math.log(b[5] / a[5]), b[6] - a[6]], dtype=torch.float64))


def X_Y_A() -> int:
    return CFG.n_voxels[0] * CFG.n_voxels[1] * len(CFG.anchor_rotations)


def test_direction_bin_recovers_yaw_for_both_headings():
    g = torch.Generator().manual_seed(1)
    yaw = torch.rand(2000, generator=g, dtype=torch.float64) * 2 * math.pi - math.pi    # [-π, π)
    bins = box_coder.direction_target(yaw)
    assert set(bins.tolist()) == {0, 1}
    # bin 0 covers [-π/2, π/2) (dir_offset -π/2, docs/model.md#3d-neck-head-and-losses)
    torch.testing.assert_close(bins, ((yaw >= -math.pi / 2) & (yaw < math.pi / 2)).logical_not().long())
    # the regressed yaw is only known up to π (sin-difference): any yaw + kπ decodes back with the bin
    k = torch.randint(-3, 4, (2000,), generator=g).double()
    got = box_coder.yaw_with_direction(yaw + k * math.pi, bins)
    assert ((got > -math.pi) & (got <= math.pi)).all()
    torch.testing.assert_close(torch.cos(got - yaw), torch.ones_like(yaw))
    # the opposite heading has the other bin and decodes to the opposite yaw
    flipped = box_coder.yaw_with_direction(yaw, 1 - bins)
    torch.testing.assert_close(torch.cos(flipped - yaw), -torch.ones_like(yaw))


def gt_box(anchor: torch.Tensor, dx=0.0, dy=0.0, l=None, yaw=None) -> torch.Tensor:
    b = anchor.clone()
    b[0] += dx
    b[1] += dy
    if l is not None:
        b[3] = l
    if yaw is not None:
        b[6] = yaw
    return b[None]


def test_assigner_hand_cases():
    anchors = make_anchors(CFG)
    k0, k90 = anchor_index(CFG, 10, 18, 0), anchor_index(CFG, 10, 18, 1)
    thr = (CFG.pos_iou_thr, CFG.neg_iou_thr, CFG.min_pos_iou)
    # a GT exactly on an anchor is positive for it; the crossed anchor at the same place is negative
    r = assign(anchors, gt_box(anchors[k0]), *thr)
    assert r.gt_index[k0] == 1 and r.pos.sum() == 1
    assert r.gt_index[k90] == 0
    # yaw snapping (BboxOverlapsNearest3D): a GT at 80° matches the 90° anchor
    r = assign(anchors, gt_box(anchors[k0], yaw=math.radians(80)), *thr)
    assert r.gt_index[k90] == 1 and r.gt_index[k0] == 0
    # a far GT: every anchor negative
    r = assign(anchors, gt_box(anchors[k0], dx=500.0), *thr)
    assert (r.gt_index == 0).all()
    # ignore band: a long GT between two anchors along x, nearer anchor k0; both IoUs in [0.45, 0.6)
    gt = gt_box(anchors[k0], dx=1.3, l=6.9)
    kn = anchor_index(CFG, 11, 18, 0)
    iou = nearest_iou(gt, anchors)[0]
    assert CFG.neg_iou_thr <= iou[kn] < iou[k0] < CFG.pos_iou_thr
    r = assign(anchors, gt, *thr)
    assert r.gt_index[k0] == 1            # below pos_iou_thr, but the GT's best anchor (>= min_pos_iou)
    assert r.gt_index[kn] == -1           # ignored: label weight 0
    assert ((r.gt_index == 0) | (torch.arange(len(anchors)) == k0) | (torch.arange(len(anchors)) == kn)).all()
    # no GT: all negative
    assert (assign(anchors, anchors[:0], *thr).gt_index == 0).all()


def test_ignored_anchors_get_zero_label_weight_and_targets_decode_to_gt():
    head = AnchorHead(CFG)
    anchors = head.anchors
    k0, kn = anchor_index(CFG, 10, 18, 0), anchor_index(CFG, 11, 18, 0)
    gt = gt_box(anchors[k0], dx=1.3, l=6.9, yaw=2.9)
    t = head.targets(gt)
    assert t.label_weights[kn] == 0 and t.label_weights[k0] == 1 and t.labels[k0] == 1 and t.labels.sum() == 1
    torch.testing.assert_close(box_coder.decode(anchors[t.pos], t.deltas), gt)
    assert t.dir_bins.tolist() == [1]     # yaw 2.9 is in [π/2, 3π/2)


def make_gts(anchors: torch.Tensor) -> torch.Tensor:
    """Two cars near anchor centres, one heading backward (dir bin 1), one crossing (90° anchor, bin 0)."""
    a = anchors[anchor_index(CFG, 12, 20, 0)]
    b = anchors[anchor_index(CFG, 20, 8, 1)]
    return torch.cat([gt_box(a, dx=0.4, dy=-0.3, l=4.3, yaw=2.8), gt_box(b, dx=-0.5, dy=0.2, l=4.6, yaw=1.45)])


def test_losses_without_gt_are_finite_and_regression_free():
    head = AnchorHead(CFG)
    out = head(torch.randn(2, CFG.neck_channels, 36, 31))
    loss = head.loss(out, [torch.zeros(0, 7), torch.zeros(0, 7)])
    assert loss["loss_bbox"] == 0 and loss["loss_dir"] == 0 and torch.isfinite(loss["loss_cls"]) and loss["loss_cls"] > 0
    with pytest.raises(ValueError, match="1 GT lists for a batch of 2"):
        head.loss(out, [torch.zeros(0, 7)])


def test_overfit_one_batch_then_predict_recovers_gt():
    torch.manual_seed(0)
    head = AnchorHead(CFG)
    X, Y, _ = CFG.n_voxels
    bev = torch.randn(1, CFG.neck_channels, Y, X)
    gts = make_gts(head.anchors)
    opt = torch.optim.Adam(head.parameters(), lr=0.02)
    totals = []
    for _ in range(40):
        loss = head.loss(head(bev), [gts])
        total = sum(loss.values())
        assert all(torch.isfinite(v) for v in loss.values())
        totals.append(float(total.detach()))
        opt.zero_grad()
        total.backward()
        opt.step()
    assert totals[-1] < 0.5 * totals[0], totals
    head.eval()
    dets = head.predict(head(bev))
    assert len(dets) == 1 and isinstance(dets[0], Detections)
    d = dets[0]
    assert d.boxes.dtype == np.float64 and d.scores.dtype == np.float64 and len(d) <= CFG.max_num
    assert (np.diff(d.scores) <= 0).all() and (d.scores > CFG.score_thr).all()
    assert ((d.boxes[:, 6] > -np.pi) & (d.boxes[:, 6] <= np.pi)).all()
    iou = bev_iou(gts.double().numpy(), d.boxes)               # (2, N)
    assert (iou.max(axis=1) > 0.5).all(), iou.max(axis=1)
    # the heading is recovered (not only the footprint): the matched box's yaw is the GT's
    best = iou.argmax(axis=1)
    assert np.allclose(np.cos(d.boxes[best, 6] - gts[:, 6].numpy()), 1, atol=0.05)


def test_head_map_cell_is_the_anchor_at_that_cell():
    """out.cls[b, a, iy, ix] scores the anchor centred on BEV cell (ix, iy) with rotation a."""
    head = AnchorHead(CFG)
    X, Y, _ = CFG.n_voxels
    ix, iy, a = 25, 3, 1
    cls = torch.zeros(1, 2, Y, X)
    cls[0, a, iy, ix] = 1
    reg = torch.zeros(1, 14, Y, X)
    reg[0, a * 7 + 3, iy, ix] = 1                                # the log-length channel of that anchor
    flat_cls, flat_reg, _ = head._flat(HeadOutput(cls, reg, torch.zeros(1, 4, Y, X)))
    k = int(flat_cls[0].argmax())
    assert k == anchor_index(CFG, ix, iy, a)
    assert flat_reg[0, k].tolist() == [0, 0, 0, 1, 0, 0, 0]
    x0, y0, _, x1, y1, _ = CFG.point_cloud_range
    torch.testing.assert_close(head.anchors[k, :2].double(), torch.tensor(
        [x0 + (ix + .5) * (x1 - x0) / X, y0 + (iy + .5) * (y1 - y0) / Y], dtype=torch.float64))


def test_loss_formulas_by_hand():
    # focal: positive with p = sigmoid(0) = 0.5 -> -log(0.5) * 0.25 * 0.5^2; negative at logit 2 -> -log(1-p) * 0.75 * p^2
    p2 = 1 / (1 + math.exp(-2))
    logits, targets, weights = torch.tensor([0.0, 2.0, 5.0]), torch.tensor([1.0, 0.0, 0.0]), torch.tensor([1.0, 1.0, 0.0])
    want = (math.log(2) * 0.25 * 0.25 + -math.log(1 - p2) * 0.75 * p2 ** 2) / 2
    assert float(losses.sigmoid_focal_loss(logits, targets, weights, 2.0)) == pytest.approx(want, rel=1e-6)
    # smooth L1 (beta 1/9, weight 2): |d| = 0.05 quadratic, |d| = 1 linear
    pred, tgt = torch.zeros(1, 7), torch.zeros(1, 7)
    pred[0, 0], pred[0, 1] = 0.05, -1.0
    want = 2.0 * (0.5 * 0.05 ** 2 * 9 + (1 - 0.5 / 9)) / 4
    assert float(losses.smooth_l1_loss(pred, tgt, 4.0)) == pytest.approx(want, rel=1e-6)
    # sin-difference: yaw off by π costs nothing, off by π/2 costs sin(π/2) = 1
    a, b = torch.zeros(2, 7), torch.zeros(2, 7)
    a[0, 6], a[1, 6] = math.pi, math.pi / 2
    pa, pb = losses.add_sin_difference(a, b)
    torch.testing.assert_close((pa - pb)[:, 6].abs(), torch.tensor([0.0, 1.0]), atol=1e-6, rtol=0)
    # direction CE, weight 0.2
    want = 0.2 * -math.log(math.exp(1) / (math.exp(1) + 1)) / 1
    assert float(losses.direction_loss(torch.tensor([[1.0, 0.0]]), torch.tensor([0]), 1.0)) == pytest.approx(want, rel=1e-6)
