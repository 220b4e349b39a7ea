"""A plain per-box Python-loop version of the DAIR-V2X evaluation protocol, written straight from
docs/evaluation.md#the-protocol-step-by-step, to check emiff_core/evaluate.py against (bench/bench_eval.py, tests/core).

Deliberately literal and slow: one box pair at a time, the IoU recomputed inside every (view, threshold)
matching as the official Evaluator does, Sutherland-Hodgman clipping with the strict `>` inside test,
point_in_box as the face-plane test, and the DAIR GT range filter done in WORLD coordinates against the
range cuboid mapped by T_world_vehicle_lidar (docs/evaluation.md#ground-truth-per-frame step 2), before mapping GT to the vehicle frame.
The only helpers it shares with the project are the corner builders of geometry/boxes.py (EMIFF protocol).

A frame is a dict: gt_corners_world (G,8,3) DAIR order, T_world_vehicle_lidar (4,4), pred_corners (P,8,3)
mmdet3d order in vehicle_lidar, pred_labels (P,), pred_scores (P,), ab_cost.
"""
from __future__ import annotations

import math

import numpy as np

from emiff_core.geometry.boxes import boxes_from_dair_corners, corners_mmdet3d

PERM_LABEL = [3, 2, 1, 0, 7, 6, 5, 4]
PERM_PRED = [0, 4, 7, 3, 1, 5, 6, 2]
THRESHOLDS = [0.3, 0.5, 0.7]
BUCKETS = [("overall", 0, 100), ("0-30", 0, 30), ("30-50", 30, 50), ("50-100", 50, 100)]


# ---- IoU (docs/evaluation.md#iou) ------------------------------------------------------------------------------------
def sh_clip(subject, clip):
    """Sutherland-Hodgman: clip polygon `subject` by the convex CCW polygon `clip`; None when empty."""
    def inside(p, a, b):
        return (b[0] - a[0]) * (p[1] - a[1]) > (b[1] - a[1]) * (p[0] - a[0])

    def cross_point(a, b, s, e):
        dc = (a[0] - b[0], a[1] - b[1])
        dp = (s[0] - e[0], s[1] - e[1])
        n1 = a[0] * b[1] - a[1] * b[0]
        n2 = s[0] * e[1] - s[1] * e[0]
        n3 = 1.0 / (dc[0] * dp[1] - dc[1] * dp[0])   # ZeroDivisionError on parallel lines -> caller's 0
        return ((n1 * dp[0] - n2 * dc[0]) * n3, (n1 * dp[1] - n2 * dc[1]) * n3)

    out = list(subject)
    a = clip[-1]
    for b in clip:
        inp, out = out, []
        s = inp[-1]
        for e in inp:
            if inside(e, a, b):
                if not inside(s, a, b):
                    out.append(cross_point(a, b, s, e))
                out.append(e)
            elif inside(s, a, b):
                out.append(cross_point(a, b, s, e))
            s = e
        a = b
        if not out:
            return None
    return out


def polygon_area(poly):
    total = 0.0
    for i in range(len(poly)):
        x1, y1 = poly[i]
        x2, y2 = poly[(i + 1) % len(poly)]
        total += x1 * y2 - x2 * y1
    return abs(total) / 2


def _dist(p, q):
    return math.sqrt(sum((p[k] - q[k]) ** 2 for k in range(3)))


def box_iou(c1, c2):
    """Canonical corners (8 x [x, y, z]) -> (iou_3d, iou_bev); any failure gives (0, 0) as in docs/evaluation.md#iou."""
    try:
        r1 = [(float(c1[i][0]), float(c1[i][1])) for i in range(4)]
        r2 = [(float(c2[i][0]), float(c2[i][1])) for i in range(4)]
        clipped = sh_clip(r1, r2)
        # ConvexHull(...).volume of a convex clip result is its shoelace area; fewer than 3 points raise there
        if clipped is not None and len(clipped) < 3:
            return 0.0, 0.0
        inter = polygon_area(clipped) if clipped is not None else 0.0
        iou_bev = inter / (polygon_area(r1) + polygon_area(r2) - inter)
        dz = max(0.0, min(c1[4][2], c2[4][2]) - max(c1[0][2], c2[0][2]))
        v1 = _dist(c1[0], c1[1]) * _dist(c1[1], c1[2]) * _dist(c1[0], c1[4])
        v2 = _dist(c2[0], c2[1]) * _dist(c2[1], c2[2]) * _dist(c2[0], c2[4])
        iou_3d = inter * dz / (v1 + v2 - inter * dz)
    except (ZeroDivisionError, OverflowError):
        return 0.0, 0.0
    if math.isnan(iou_3d) or math.isnan(iou_bev):
        return 0.0, 0.0
    return float(iou_3d), float(iou_bev)


# ---- range filter (docs/evaluation.md#range-buckets) -------------------------------------------------------------------------
def range_box(x0, y0, z0, x1, y1, z1):
    """range2box corner order: x0y0z0, x1y0z0, x1y1z0, x0y1z0, then the same four at z1."""
    return [[x0, y0, z0], [x1, y0, z0], [x1, y1, z0], [x0, y1, z0],
            [x0, y0, z1], [x1, y0, z1], [x1, y1, z1], [x0, y1, z1]]


def _side(a, b, p):
    return (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])


def above_face(p, face):
    """1 when p is on or above the face plane (vertically) and its orthogonal projection is in the quad."""
    u = [face[1][k] - face[0][k] for k in range(3)]
    v = [face[2][k] - face[0][k] for k in range(3)]
    n = [u[1] * v[2] - u[2] * v[1], u[2] * v[0] - u[0] * v[2], u[0] * v[1] - u[1] * v[0]]
    d = sum(face[0][k] * n[k] for k in range(3))
    z_plane = (d - n[0] * p[0] - n[1] * p[1]) / n[2]
    t = (sum(n[k] * p[k] for k in range(3)) - d) / sum(x * x for x in n)
    q = (p[0] - n[0] * t, p[1] - n[1] * t)
    f = face
    in_quad = (_side(f[0], f[1], q) * _side(f[2], f[3], q) >= 0 and _side(f[1], f[2], q) * _side(f[3], f[0], q) >= 0)
    return 1 if (z_plane <= p[2] and in_quad) else 0


def point_in_box(p, box):
    return above_face(p, box[:4]) + above_face(p, box[4:]) == 1


def keep_box(corners, box):
    return any(point_in_box([float(c) for c in corner], box) for corner in corners)


def _transform(T, p):
    return [sum(T[i][k] * p[k] for k in range(3)) + T[i][3] for i in range(3)]


# ---- matching and AP (docs/evaluation.md#matching, docs/evaluation.md#ap) ----------------------------------------------------------------
def compute_type(gts, preds, thr, view):
    """gts: [canonical corners], preds: [(canonical corners, score)] -> ([(score, is_tp)], num_gt)."""
    pool = sorted(preds, key=lambda x: -x[1])    # Python's sort is stable
    result = []
    for gt in gts:
        best, best_i = thr, None
        for i, (box, _) in enumerate(pool):
            iou_3d, iou_bev = box_iou(gt, box)
            iou = iou_bev if view == "bev" else iou_3d
            if iou >= best:                       # >=: ties go to the later, lower-scored prediction
                best, best_i = iou, i
        if best_i is not None:
            result.append((pool[best_i][1], True))
            del pool[best_i]
    result += [(score, False) for _, score in pool]
    return result, len(gts)


def compute_ap(entries, num_gt):
    if num_gt == 0:
        return float("nan")
    entries = sorted(entries, key=lambda x: -x[0])
    tp, prec, rec = 0, [], []
    for i, (_, is_tp) in enumerate(entries):
        tp += 1 if is_tp else 0
        prec.append(tp / (i + 1))
        rec.append(tp / num_gt)
    for i in range(len(prec) - 2, -1, -1):
        prec[i] = max(prec[i], prec[i + 1])
    idx = [i for i in range(len(rec) - 1) if rec[i + 1] != rec[i]]
    return float(np.sum(np.array([(rec[i + 1] - rec[i]) * prec[i + 1] for i in idx], dtype=np.float64)))


# ---- per-frame preparation -----------------------------------------------------------------------
def _frame_boxes(frame, protocol, bucket, car_label):
    """-> (GT canonical corners list, [(pred canonical corners, score)]) for one bucket."""
    name, x0, x1 = bucket
    T = np.asarray(frame["T_world_vehicle_lidar"], dtype=np.float64)
    T_vw = np.linalg.inv(T)
    rbox = range_box(x0, -39.68, -3, x1, 39.68, 1)
    gts = []
    for world in np.asarray(frame["gt_corners_world"], dtype=np.float64).reshape(-1, 8, 3):
        veh = np.array([_transform(T_vw, c) for c in world])
        if protocol == "dair":
            if keep_box(world, [_transform(T, c) for c in rbox]):
                gts.append(veh[PERM_LABEL])
            continue
        box = boxes_from_dair_corners(veh[None])[0]
        mm = corners_mmdet3d(box[None])[0]
        if not (0 < box[0] < 100 and -40 < box[1] < 40):
            continue
        if name == "overall" or keep_box(mm, rbox):
            gts.append(mm[PERM_PRED])
    preds = []
    for corners, label, score in zip(frame["pred_corners"], frame["pred_labels"], frame["pred_scores"]):
        corners = np.asarray(corners, dtype=np.float64)
        if int(label) != car_label:
            continue
        if (protocol == "emiff" and name == "overall") or keep_box(corners, rbox):
            preds.append((corners[PERM_PRED], float(score)))
    return gts, preds


def reference_raw_ap(frames, protocol="dair", car_label=2):
    """(view, threshold, bucket) -> AP in [0, 1]."""
    out = {}
    for bucket in BUCKETS:
        prepared = [_frame_boxes(fr, protocol, bucket, car_label) for fr in frames]
        for view in ("3d", "bev"):
            for thr in THRESHOLDS:
                entries, num_gt = [], 0
                for gts, preds in prepared:
                    res, n = compute_type(gts, preds, thr, view)
                    entries += res
                    num_gt += n
                out[view, thr, bucket[0]] = compute_ap(entries, num_gt)
    return out


def reference_evaluate(frames, protocol="dair", car_label=2):
    """The same table layout as emiff_core.evaluate.Evaluator.result()."""
    raw = reference_raw_ap(frames, protocol, car_label)
    table = {view: {str(thr): {b[0]: float("%.2f" % (raw[view, thr, b[0]] * 100)) for b in BUCKETS}
                    for thr in (0.5, 0.3, 0.7)} for view in ("3d", "bev")}
    table["ab_bytes"] = float(sum(float(fr.get("ab_cost", 0)) for fr in frames) / len(frames)) if frames else 0.0
    table["frames"] = len(frames)
    return table
