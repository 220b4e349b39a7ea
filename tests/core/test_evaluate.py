"""The DAIR-V2X protocol (emiff_core/evaluate.py) on hand-worked cases, and against the plain-loop reference.

AP by hand follows docs/evaluation.md#ap: sort by score; precision p_i = tp_i/(i+1) made non-increasing from the right;
recall r_i = tp_i/num_gt; AP = sum over i with r_{i+1} != r_i of (r_{i+1} - r_i) * p_{i+1}. The step of the
first-ranked prediction is never counted (the "first-step quirk").
"""
from __future__ import annotations

import math

import numpy as np
import pytest

from emiff_core.evaluate import BUCKETS, EvalError, Evaluator, bucket_masks, compute_ap, evaluate, round_ap
from emiff_core.geometry.boxes import corners_dair, corners_mmdet3d

from tests.core.eval_frames import synthetic_frames, vectorised_raw_ap
from tests.core.eval_reference import reference_raw_ap

CAR = 2


def car(x, y=0.0, yaw=0.0, l=4.5, w=1.8):
    return [x, y, -1.0, l, w, 1.5, yaw]       # corners z in [-1.75, -0.25]: inside z in [-3, 1)


def frame(gt, preds=(), scores=(), labels=None):
    gt = np.array(gt, float).reshape(-1, 7)
    preds = np.array(preds, float).reshape(-1, 7)
    labels = [CAR] * len(preds) if labels is None else labels
    return corners_dair(gt), corners_mmdet3d(preds), np.array(labels), np.array(scores, float), 0.0


def ap(result, bucket="overall", thr="0.5", view="3d"):
    return result[view][thr][bucket]


def all_views(result, bucket="overall"):
    return {ap(result, bucket, t, v) for v in ("3d", "bev") for t in ("0.3", "0.5", "0.7")}


def test_perfect_predictions():
    gts = [car(5), car(10, 3), car(15, -3), car(20)]
    # 4 TP: r = .25 .5 .75 1, p = 1 -> AP = 3 * 0.25 = 0.75 (the first step is dropped)
    res = evaluate([frame(gts, gts, [0.9, 0.8, 0.7, 0.6])])
    assert all_views(res) == {75.0} and all_views(res, "0-30") == {75.0}
    assert math.isnan(ap(res, "30-50")) and math.isnan(ap(res, "50-100"))   # no GT there
    assert res["frames"] == 1


def test_one_miss():
    gts = [car(5), car(10, 3), car(15, -3), car(20)]
    # 3 TP on 4 GT: r = .25 .5 .75, p = 1 -> AP = .25 + .25 = 0.5
    assert all_views(evaluate([frame(gts, gts[:3], [0.9, 0.8, 0.7])])) == {50.0}


def test_false_positive_ranked_above():
    gts = [car(5), car(10, 3)]
    preds = [car(25, 20), gts[0], gts[1]]       # FP far from every GT
    # order FP, TP, TP: tp 0 1 2, p 0 .5 .667 -> .667 .667 .667, r 0 .5 1
    # -> AP = .5 * .667 + .5 * .667 = 0.6667
    assert all_views(evaluate([frame(gts, preds, [0.95, 0.9, 0.8])])) == {66.67}


def test_false_positive_ranked_below():
    gts = [car(5), car(10, 3)]
    preds = [car(25, 20), gts[0], gts[1]]
    # order TP, TP, FP: r .5 1 1, p 1 1 .667 -> AP = (1 - .5) * 1 = 0.5
    assert all_views(evaluate([frame(gts, preds, [0.1, 0.9, 0.8])])) == {50.0}


def test_equal_iou_tie_goes_to_the_lower_scored_prediction():
    gts = [car(10)]
    # two exact copies (IoU 1 both): the later, lower-scored one (0.8) is the TP, 0.9 the FP
    # order FP(.9), TP(.8): tp 0 1, p 0 .5 -> .5 .5, r 0 1 -> AP = 1 * .5 = 0.5
    # (if the 0.9 won: TP, FP -> r 1 1 -> AP 0)
    assert all_views(evaluate([frame(gts, [gts[0], gts[0]], [0.9, 0.8])])) == {50.0}


def test_equal_scores_keep_frame_order_and_tp_before_fp():
    a = frame([car(10)], [car(10)], [0.5])              # TP 0.5
    b = frame([car(12)], [car(28, 20)], [0.5])          # a missed GT and an FP 0.5
    # frames a, b: stable sort keeps TP, FP: r .5 .5, p 1 .5 -> no recall change after the first -> AP 0
    assert all_views(evaluate([a, b])) == {0.0}
    # frames b, a: FP, TP: tp 0 1, p 0 .5 -> .5 .5, r 0 .5 -> AP = .5 * .5 = 0.25
    assert all_views(evaluate([b, a])) == {25.0}
    # within one frame the TPs come first whatever the score order: FP listed before the TP, equal scores
    # -> list TP, FP -> r 1 1 -> AP 0 (score order FP, TP would give 0.5)
    assert all_views(evaluate([frame([car(10)], [car(28, 20), car(10)], [0.5, 0.5])])) == {0.0}


def test_box_straddling_a_border_counts_in_both_buckets():
    gts = [car(10), car(30)]                           # the second spans x 27.75 .. 32.25
    res = evaluate([frame(gts, gts, [0.9, 0.8])])
    # overall and 0-30: 2 GT, 2 TP -> r .5 1 -> AP 0.5; 30-50: 1 GT, 1 TP -> r 1 -> AP 0 (first step)
    assert all_views(res) == {50.0} and all_views(res, "0-30") == {50.0}
    assert all_views(res, "30-50") == {0.0}
    assert math.isnan(ap(res, "50-100"))


def test_range_box_borders():
    # docs/evaluation.md#range-buckets point_in_box: x0<=x<=x1, y0<=y<=y1, z0<=z<z1 on any corner
    c = corners_dair(np.array([
        [28.0, 0, -1, 4.0, 1.8, 1.5, 0],        # x 26..30: touches 30 -> 0-30 and 30-50
        [10.0, 0, 1.75, 4.0, 1.8, 1.5, 0],      # bottom exactly at z = 1: top face exclusive -> nowhere
        [10.0, 0, -3.75, 4.0, 1.8, 1.5, 0],     # top exactly at z = -3: bottom inclusive -> kept
        [10.0, 40.58, -1, 4.0, 1.8, 1.5, 0],    # y 39.68 .. 41.48: touches the side -> kept
        [-2.0, 0, -1, 4.0, 1.8, 1.5, 0],        # x -4 .. 0: touches x = 0 -> kept
        [102.5, 0, -1, 4.0, 1.8, 1.5, 0],       # x 100.5 .. 104.5 -> nowhere
    ]))
    m = bucket_masks(c)                          # (R, N), buckets overall, 0-30, 30-50, 50-100
    np.testing.assert_array_equal(m, [[1, 0, 1, 1, 1, 0], [1, 0, 1, 1, 1, 0], [1, 0, 0, 0, 0, 0], [0, 0, 0, 0, 0, 0]])


def test_box_with_yaw_90_degrees():
    gts = [car(10, 0, math.pi / 2), car(20, 5)]
    preds = [car(20, 5), car(10, 0, -math.pi / 2), car(10, 0, 0.0)]
    # the -90 copy is the same box (IoU 1); the yaw-0 box at the same centre overlaps 1.8 x 1.8:
    # IoU = 3.24 / (8.1 + 8.1 - 3.24) = 0.25 < 0.3 -> FP.  Order TP .9, TP .8, FP .7: r .5 1 1 -> AP 0.5
    # (ignoring yaw the yaw-0 box would tie at IoU 1, win as the lower-scored one, and AP would be 0.3333)
    assert all_views(evaluate([frame(gts, preds, [0.9, 0.8, 0.7])])) == {50.0}


def test_empty_frame_with_predictions_adds_false_positives():
    a = frame([car(10)], [car(10)], [0.9])
    b = frame([car(10), car(20, 3)], [car(10), car(20, 3)], [0.8, 0.7])
    c = frame([], [car(15)], [0.85])                    # no GT, one prediction
    # order TP .9, FP .85, TP .8, TP .7: tp 1 1 2 3, p 1 .5 .667 .75 -> 1 .75 .75 .75, r 1/3 1/3 2/3 1
    # -> AP = (1/3) * .75 + (1/3) * .75 = 0.5   (without frame c: 2/3)
    assert all_views(evaluate([a, b, c])) == {50.0}
    assert all_views(evaluate([a, b])) == {66.67}


def test_num_gt_zero_is_nan():
    res = evaluate([frame([], [car(10)], [0.9]), frame([], [], [])])
    assert all(math.isnan(ap(res, b[0], t, v)) for b in BUCKETS for t in ("0.3", "0.5", "0.7") for v in ("3d", "bev"))
    assert math.isnan(compute_ap(np.zeros(0, bool), 0))


def test_no_predictions_at_all_is_zero():
    assert all_views(evaluate([frame([car(10)], [], [])])) == {0.0}


def test_non_car_labels_are_ignored():
    gts = [car(10), car(20, 3)]
    # the label-0 copy (score .95) would be an FP ranked first (AP .6667) if it counted; it does not
    assert all_views(evaluate([frame(gts, [car(25, 20)] + gts, [0.95, 0.9, 0.8], labels=[0, CAR, CAR])])) == {50.0}


def test_3d_and_bev_differ_on_height():
    gts = [car(10), car(20, 3)]
    lifted = list(gts[1])
    lifted[2] += 0.75                                    # half the height: IoU_3d = .75/2.25 = 1/3, IoU_bev = 1
    res = evaluate([frame(gts, [gts[0], lifted], [0.9, 0.8])])
    # bev: 2 TP -> 0.5 everywhere; 3d at 0.3: 2 TP -> 0.5; at 0.5 and 0.7 one TP (.9) -> r .5 .5 -> 0
    assert {ap(res, thr=t, view="bev") for t in ("0.3", "0.5", "0.7")} == {50.0}
    assert ap(res, thr="0.3") == 50.0 and ap(res, thr="0.5") == 0.0 and ap(res, thr="0.7") == 0.0


def test_emiff_protocol_centre_filter_and_unfiltered_predictions():
    gts = [car(10), car(20, 3), car(-1.0, 0)]           # the last: centre x < 0, corners reach x = 1.25
    preds = [car(120, 0), car(10), car(20, 3)]          # FP beyond 100 m
    f = frame(gts, preds, [0.95, 0.9, 0.8])
    # dair: GT 3 (any corner in range), the FP is range-filtered: TP .9, TP .8, r 1/3 2/3 -> AP 1/3
    assert all_views(evaluate([f], "dair")) == {33.33}
    # emiff: GT 2 (centre filter), FP kept: FP, TP, TP -> 0.6667 (as in test_false_positive_ranked_above)
    assert all_views(evaluate([f], "emiff")) == {66.67}


def test_ab_bytes_is_the_mean_cost():
    f1, f2 = list(frame([car(10)], [car(10)], [0.9])), list(frame([car(10)], [], []))
    f1[4], f2[4] = 100.0, 44.0
    assert evaluate([f1, f2])["ab_bytes"] == 72.0


def test_round_ap_is_the_official_format():
    assert round_ap(2 / 3) == 66.67 and round_ap(0.123449) == 12.34 and math.isnan(round_ap(float("nan")))


def test_bad_input_is_one_line_error():
    ev = Evaluator()
    with pytest.raises(EvalError, match="frame 000123: pred_corners must have shape"):
        ev.add_frame(np.zeros((0, 8, 3)), np.zeros((2, 8)), [2, 2], [0.1, 0.2], frame_id="000123")
    with pytest.raises(EvalError, match="expected equal counts"):
        ev.add_frame(np.zeros((0, 8, 3)), np.zeros((2, 8, 3)), [2], [0.1, 0.2])
    with pytest.raises(EvalError, match="protocol must be one of"):
        Evaluator("kitti")


@pytest.mark.parametrize("protocol", ["dair", "emiff"])
def test_vectorised_equals_plain_loop_reference(protocol):
    # synthetic frames with tilted vehicle poses: the reference filters GT in world coordinates against the
    # transformed range cuboid, the evaluator in the vehicle frame; scores have 3 decimals, so ties occur
    frames = synthetic_frames(6, seed=11)
    raw, table = vectorised_raw_ap(frames, protocol)
    ref = reference_raw_ap(frames, protocol)
    assert set(raw) == set(ref)
    for key in ref:
        if math.isnan(ref[key]):
            assert math.isnan(raw[key]), key
        else:
            assert raw[key] == pytest.approx(ref[key], abs=1e-12), key
    assert 0 < table["3d"]["0.5"]["overall"] < 100


def test_chunked_matching_equals_single_chunk(monkeypatch):
    import emiff_core.evaluate as ev_mod
    frames = synthetic_frames(12, seed=5)
    whole, _ = vectorised_raw_ap(frames)
    monkeypatch.setattr(ev_mod, "_CHUNK_CELLS", 1)       # one frame per chunk
    chunked, _ = vectorised_raw_ap(frames)
    assert chunked == whole
