"""The DAIR-V2X VIC3D evaluation protocol (docs/evaluation.md#the-protocol-step-by-step), vectorised: frames in, AP tables out.

Per frame the caller gives GT corners in `vehicle_lidar`, DAIR `world_8_points` order (as the reader maps
them, docs/evaluation.md#ground-truth-per-frame step 3), and predictions as mmdet3d corners with labels and scores (a submission file, docs/evaluation.md#result-files).

protocol "dair" (OpenDAIRV2X v2x/eval.py):
  - range buckets Overall x∈[0,100], 0-30, 30-50, 50-100 with y∈[-39.68,39.68], z∈[-3,1) (docs/evaluation.md#range-buckets, not
    Euclidean); a box is kept when ANY of its 8 corners satisfies x0<=x<=x1, y0<=y<=y1, z0<=z<z1; applied to
    GT and to predictions; a box straddling a border counts in both buckets.
    The official GT filter runs in world coordinates against the transformed cuboid, RectFilter(T_vw(range)),
    whose point_in_box tests the signed side of the bottom and top face planes and the orthogonal projection
    onto the face against the face quad. Those are plane-side and in-polygon tests, invariant under the rigid
    map T_wv, so testing T_wv(world corners) against the axis-aligned cuboid in the vehicle frame gives the same
    answer (up to float rounding exactly at a border). tests/core/eval_reference.py does it the world way; the two
    agree in tests and in the bench.
  - class: predictions with label == car_label (2, the car superclass of docs/evaluation.md#classes-and-thresholds); GT are all car.
  - IoU (docs/evaluation.md#iou): GT corners through perm_label, predictions through perm_pred (geometry/iou.py).
  - matching (docs/evaluation.md#matching) per (frame, view, threshold, bucket): predictions sorted by score, descending, stable;
    for each GT in label order the remaining prediction with the highest IoU >= thr is its TP, ties going to
    the later (lower-scored) one; the leftovers are FP. Per frame the list is TPs in GT order, then FPs in
    score order.
  - AP (docs/evaluation.md#ap): all frames' lists concatenated in frame order, stable-sorted by score; precision made
    non-increasing from the right; AP = Σ over recall changes (recall[i+1]-recall[i])·precision[i+1], which
    drops the first prediction's recall step (the "first-step quirk": perfect predictions on n GT score
    (n-1)/n). float64 throughout.
protocol "emiff" (docs/evaluation.md#emiffs-protocol, EMIFF's dair_vic_dataset.evaluate):
  - GT corners are rebuilt as mmdet3d corners from the (x,y,z,l,w,h,yaw) box (roll/pitch dropped, as its
    KITTI conversion does) and go through perm_pred like the predictions.
  - Overall: GT kept when its BEV centre is strictly inside (0,100)x(-40,40), no z test; predictions are NOT
    range-filtered. The breakdown buckets (not part of EMIFF) additionally apply the DAIR any-corner bucket
    rule to GT and predictions, so a far prediction is not an FP of the 0-30 bucket.
  - labels: EMIFF's own class id for car is 0; result files of this project use the DAIR convention 2, so
    car_label stays a parameter (default 2 for both protocols).

Output: {"3d": {"0.5": {"overall", "0-30", "30-50", "50-100"}, "0.3": ..., "0.7": ...}, "bev": ...,
"ab_bytes": mean ab_cost per frame (docs/evaluation.md#ab-bytes-per-frame), "frames": N}; AP in percent as the official "%.2f" prints it, kept
as float(f"{100*AP:.2f}"). num_gt = 0 gives NaN (the official gives NaN too when there are predictions, and an
empty sum 0.00 when a bucket has neither GT nor predictions; NaN is reported for both here).
"""
from __future__ import annotations

from dataclasses import dataclass, field

import numpy as np

from emiff_core.errors import EmiffCoreError
from emiff_core.geometry.boxes import boxes_from_dair_corners, corners_mmdet3d
from emiff_core.geometry.iou import PERM_DAIR, PERM_MMDET3D, paired_iou_corners

THRESHOLDS = (0.3, 0.5, 0.7)                 # docs/evaluation.md#classes-and-thresholds iou_threshold_dict["car"]
VIEWS = ("3d", "bev")
BUCKETS = (("overall", 0.0, 100.0), ("0-30", 0.0, 30.0), ("30-50", 30.0, 50.0), ("50-100", 50.0, 100.0))
RANGE_Y_M = (-39.68, 39.68)                  # docs/evaluation.md#range-buckets --extended-range y and z of the benchmark scripts
RANGE_Z_M = (-3.0, 1.0)
EMIFF_BEV_RANGE_M = (0.0, -40.0, 100.0, 40.0)  # docs/evaluation.md#emiffs-protocol ObjectRangeFilter (x0, y0, x1, y1), strict
PROTOCOLS = ("dair", "emiff")
CAR_LABEL = 2                                # docs/evaluation.md#classes-and-thresholds superclass 2 = car
_CHUNK_CELLS = 2_000_000                     # frames x GT x predictions per matching step


class EvalError(EmiffCoreError):
    """Bad evaluator input: the message names the frame, field, expected and got."""


def bucket_masks(corners: np.ndarray) -> np.ndarray:
    """(N, 8, 3) vehicle-frame corners -> (R, N) kept per bucket by docs/evaluation.md#range-buckets: ANY corner with x0<=x<=x1,
    y0<=y<=y1, z0<=z<z1 (point_in_box: bottom face inclusive, top face exclusive, sides inclusive)."""
    x, y, z = corners[None, ..., 0], corners[None, ..., 1], corners[None, ..., 2]   # (1, N, 8)
    x0 = np.array([b[1] for b in BUCKETS])[:, None, None]
    x1 = np.array([b[2] for b in BUCKETS])[:, None, None]
    yz = (y >= RANGE_Y_M[0]) & (y <= RANGE_Y_M[1]) & (z >= RANGE_Z_M[0]) & (z < RANGE_Z_M[1])
    return ((x >= x0) & (x <= x1) & yz).any(axis=-1)                               # (R, N)


@dataclass
class _Frame:
    """One frame after the protocol's GT/prediction preparation (canonical corners, bucket masks)."""
    gt: np.ndarray        # (G, 8, 3) canonical corners
    gt_in: np.ndarray     # (R, G) bool, bucket membership
    pred: np.ndarray      # (P, 8, 3) canonical corners, score-descending (stable)
    scores: np.ndarray    # (P,)
    pred_in: np.ndarray   # (R, P) bool
    ab_cost: float


def _array(value, shape_tail: tuple, what: str, where: str) -> np.ndarray:
    arr = np.asarray(value, dtype=np.float64)
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise EvalError(f"{where}: {what} must have shape (N{''.join(f', {d}' for d in shape_tail)}), got {arr.shape}")
    if not np.isfinite(arr).all():
        raise EvalError(f"{where}: {what} holds non-finite values")
    return arr


def _prepare(gt_corners, pred_corners, pred_labels, pred_scores, ab_cost, protocol: str, car_label: int,
             where: str) -> _Frame:
    gt = _array(gt_corners, (8, 3), "gt_corners", where)                    # (G, 8, 3) DAIR order
    pred = _array(pred_corners, (8, 3), "pred_corners", where)              # (P, 8, 3) mmdet3d order
    labels = np.asarray(pred_labels).reshape(-1)
    scores = _array(pred_scores, (), "pred_scores", where)
    if len(labels) != len(pred) or len(scores) != len(pred):
        raise EvalError(f"{where}: {len(pred)} pred_corners, {len(labels)} pred_labels, {len(scores)} pred_scores; "
                        "expected equal counts")
    if not np.isfinite(float(ab_cost)):
        raise EvalError(f"{where}: ab_cost must be finite, got {ab_cost!r}")
    keep = labels == car_label                                               # docs/evaluation.md#classes-and-thresholds superclass filter
    pred, scores = pred[keep], scores[keep]
    order = np.argsort(-scores, kind="stable")                               # docs/evaluation.md#matching stable, descending
    pred, scores = pred[order], scores[order]
    pred_in = bucket_masks(pred)                                             # (R, P)
    if protocol == "dair":
        gt_in = bucket_masks(gt)                                             # (R, G)
        gt_canon = gt[:, list(PERM_DAIR)]
    else:   # "emiff": GT rebuilt as mmdet3d corners, centre filter, predictions unfiltered overall (docs/evaluation.md#emiffs-protocol)
        boxes = boxes_from_dair_corners(gt)                                  # (G, 7)
        gt_m = corners_mmdet3d(boxes)
        bx0, by0, bx1, by1 = EMIFF_BEV_RANGE_M
        centre_ok = (boxes[:, 0] > bx0) & (boxes[:, 0] < bx1) & (boxes[:, 1] > by0) & (boxes[:, 1] < by1)
        gt_in = bucket_masks(gt_m) & centre_ok                               # (R, G)
        gt_in[0] = centre_ok
        pred_in[0] = True
        gt_canon = gt_m[:, list(PERM_MMDET3D)]
    return _Frame(gt_canon, gt_in, pred[:, list(PERM_MMDET3D)], scores, pred_in, float(ab_cost))


def compute_ap(tp_sorted: np.ndarray, num_gt: int) -> float:
    """docs/evaluation.md#ap on a score-sorted TP flag list: all-point area without a (0, 0) sentinel. NaN when num_gt == 0."""
    if num_gt == 0:
        return float("nan")
    num_tp = np.cumsum(tp_sorted, dtype=np.float64)                          # (n,)
    precision = num_tp / np.arange(1, len(num_tp) + 1)
    recall = num_tp / num_gt
    precision = np.maximum.accumulate(precision[::-1])[::-1]                 # non-increasing from the right
    idx = np.nonzero(recall[1:] != recall[:-1])[0]
    return float(np.sum((recall[idx + 1] - recall[idx]) * precision[idx + 1]))


def round_ap(ap: float) -> float:
    """AP (0..1) -> percent exactly as the official "%.2f" prints it, as a float (NaN stays NaN)."""
    return float("%.2f" % (ap * 100))


@dataclass
class _Lists:
    """Per (view, bucket, threshold): the concatenated TP/FP entries with their ordering keys."""
    score: list = field(default_factory=list)
    frame: list = field(default_factory=list)
    group: list = field(default_factory=list)   # 0 TP, 1 FP: TPs come first within a frame
    order: list = field(default_factory=list)   # GT rank for a TP, score rank for an FP
    tp: list = field(default_factory=list)


def _chunk_iou(gt: np.ndarray, pred: np.ndarray, gt_ok: np.ndarray, pred_ok: np.ndarray) -> np.ndarray:
    """Padded (F, G, 8, 3), (F, P, 8, 3) corners with validity -> (2, F, G, P) IoU (3d, bev), 0 where padded.

    The polygon work runs only on pairs whose circumscribed BEV circles meet (the rest have no overlap).
    """
    F, G, P = gt.shape[0], gt.shape[1], pred.shape[1]
    qg, qp = gt[..., :4, :2], pred[..., :4, :2]                               # (F, G, 4, 2), (F, P, 4, 2)
    cg, cp = qg.mean(axis=2), qp.mean(axis=2)                                 # (F, G, 2), (F, P, 2)
    rg = np.linalg.norm(qg - cg[:, :, None], axis=-1).max(axis=-1)            # (F, G)
    rp = np.linalg.norm(qp - cp[:, :, None], axis=-1).max(axis=-1)            # (F, P)
    d = np.linalg.norm(cg[:, :, None, :] - cp[:, None, :, :], axis=-1)       # (F, G, P)
    near = (d <= rg[:, :, None] + rp[:, None, :] + 1e-6) & gt_ok[:, :, None] & pred_ok[:, None, :]
    f, g, p = np.nonzero(near)
    iou = np.zeros((2, F, G, P))
    if len(f):
        iou[0, f, g, p], iou[1, f, g, p] = paired_iou_corners(gt[f, g], pred[f, p])
    return iou


def _greedy(iou: np.ndarray, gt_in: np.ndarray, pred_in: np.ndarray) -> np.ndarray:
    """docs/evaluation.md#matching for a chunk at once: (2, F, G, P) IoU, (R, F, G), (R, F, P) bucket masks -> (2, R, T, F, P) GT rank
    of the TP each prediction became, -1 for an FP; vectorised over (view, bucket, threshold, frame).

    Only pairs with IoU >= the lowest threshold can match, so each GT keeps its K candidate predictions
    (ascending prediction index = descending score) and the sequential loop over GT ranks runs on (.., F, K).
    """
    V, F, G, P = iou.shape
    R, T = gt_in.shape[0], len(THRESHOLDS)
    near = iou.max(axis=0) >= min(THRESHOLDS)                                 # (F, G, P)
    K = max(int(near.sum(axis=-1).max(initial=0)), 1)
    cand = np.argsort(~near, axis=-1, kind="stable")[..., :K]                 # (F, G, K) ascending p
    cand_ok = np.take_along_axis(near, cand, axis=-1)                         # (F, G, K)
    cand_iou = np.take_along_axis(iou, np.broadcast_to(cand, (V, F, G, K)), axis=-1)  # (V, F, G, K)
    # flatten (view, bucket, threshold) into Q = V*R*T rows so that gathers index two axes only
    q_view = np.repeat(np.arange(V), R * T)                                   # (Q,)
    q_bucket = np.tile(np.repeat(np.arange(R), T), V)
    thr = np.tile(np.asarray(THRESHOLDS), V * R)[:, None, None]               # (Q, 1, 1)
    avail = pred_in[q_bucket].copy()                                          # (Q, F, P)
    rank = np.full((V * R * T, F, P), -1, dtype=np.int32)
    rows = np.arange(F)[:, None]
    for g in range(G):
        idx = cand[:, g]                                                      # (F, K)
        c = cand_iou[q_view, :, g]                                            # (Q, F, K)
        ok = avail[:, rows, idx] & (c >= thr) & cand_ok[None, :, g] & gt_in[q_bucket, :, g][..., None]
        val = np.where(ok, c, -1.0)
        k = K - 1 - np.argmax(val[..., ::-1], axis=-1)                        # (Q, F) last max: ties -> lower score
        hit = np.take_along_axis(ok, k[..., None], axis=-1)[..., 0]           # (Q, F)
        q, f = np.nonzero(hit)
        j = idx[f, k[q, f]]
        avail[q, f, j] = False
        rank[q, f, j] = g
    rank = rank.reshape(V, R, T, F, P)
    return rank


def _match_chunk(frames: list[_Frame], first_frame: int, lists: dict) -> None:
    """Pad the chunk's frames, compute IoU and matching, append every bucket's TP/FP entries to `lists`."""
    F, R, T = len(frames), len(BUCKETS), len(THRESHOLDS)
    G = max(1, max(len(fr.gt) for fr in frames))        # padded sizes, at least 1 so that gathers work
    P = max(1, max(len(fr.pred) for fr in frames))
    gt_in, pred_in = np.zeros((R, F, G), bool), np.zeros((R, F, P), bool)
    gt_ok, pred_ok = np.zeros((F, G), bool), np.zeros((F, P), bool)
    gt, pred = np.zeros((F, G, 8, 3)), np.zeros((F, P, 8, 3))
    scores = np.zeros((F, P))
    for f, fr in enumerate(frames):
        n, m = len(fr.gt), len(fr.pred)
        gt_in[:, f, :n], pred_in[:, f, :m] = fr.gt_in, fr.pred_in
        gt_ok[f, :n], pred_ok[f, :m] = True, True
        gt[f, :n], pred[f, :m], scores[f, :m] = fr.gt, fr.pred, fr.scores
    rank = _greedy(_chunk_iou(gt, pred, gt_ok, pred_ok), gt_in, pred_in)       # (V, R, T, F, P)
    frame_idx = np.broadcast_to(np.arange(first_frame, first_frame + F)[:, None], (F, P))
    p_idx = np.broadcast_to(np.arange(P)[None, :], (F, P))
    for v in range(len(VIEWS)):
        for r in range(R):
            m = pred_in[r]
            for t in range(T):
                lst = lists[v, r, t]
                rk = rank[v, r, t][m]
                is_tp = rk >= 0
                lst.score.append(scores[m]), lst.frame.append(frame_idx[m]), lst.tp.append(is_tp)
                lst.group.append(np.where(is_tp, 0, 1)), lst.order.append(np.where(is_tp, rk, p_idx[m]))


def _chunk_bounds(frames: list[_Frame]):
    """Consecutive (start, stop) frame ranges whose padded blocks stay under _CHUNK_CELLS: this bounds both
    the IoU block (F, G, P) and the matching state (24, F, P), with G counted as at least 8."""
    start = 0
    while start < len(frames):
        stop, G, P = start, 1, 1
        while stop < len(frames):
            g2, p2 = max(G, len(frames[stop].gt)), max(P, len(frames[stop].pred))
            if stop > start and (stop - start + 1) * max(g2, 8) * p2 > _CHUNK_CELLS:
                break
            G, P, stop = g2, p2, stop + 1
        yield start, stop
        start = stop


class Evaluator:
    """Accumulates frames (in dataset order), then scores them all at once with `result()`."""

    def __init__(self, protocol: str = "dair", car_label: int = CAR_LABEL):
        if protocol not in PROTOCOLS:
            raise EvalError(f"protocol must be one of {', '.join(PROTOCOLS)}, got {protocol!r}")
        self.protocol, self.car_label = protocol, int(car_label)
        self._frames: list[_Frame] = []
        self._raw: tuple[int, dict] | None = None   # (frame count, raw APs): result() after raw_ap() is free

    def add_frame(self, gt_corners, pred_corners, pred_labels, pred_scores, ab_cost: float = 0.0,
                  frame_id: str | None = None) -> None:
        """gt_corners (G,8,3) vehicle_lidar DAIR order; pred_corners (P,8,3) mmdet3d; labels (P,); scores (P,)."""
        where = f"frame {frame_id if frame_id is not None else len(self._frames)}"
        self._frames.append(_prepare(gt_corners, pred_corners, pred_labels, pred_scores, ab_cost,
                                     self.protocol, self.car_label, where))

    def num_gt(self) -> dict[str, int]:
        """GT count per bucket after the protocol's range filter."""
        return {name: int(sum(fr.gt_in[r].sum() for fr in self._frames)) for r, (name, _, _) in enumerate(BUCKETS)}

    def raw_ap(self) -> dict[tuple[str, float, str], float]:
        """(view, threshold, bucket) -> AP in [0, 1], unrounded."""
        if self._raw is not None and self._raw[0] == len(self._frames):
            return self._raw[1]
        lists = {(v, r, t): _Lists() for v in range(2) for r in range(len(BUCKETS)) for t in range(len(THRESHOLDS))}
        for start, stop in _chunk_bounds(self._frames):
            _match_chunk(self._frames[start:stop], start, lists)
        counts = self.num_gt()
        out = {}
        for (v, r, t), lst in lists.items():
            cat = [np.concatenate(x) if x else np.zeros(0) for x in (lst.score, lst.frame, lst.group, lst.order, lst.tp)]
            score, frame, group, order, tp = cat
            # docs/evaluation.md#ap: frame lists concatenated in dataset order, then a stable sort by descending score
            idx = np.lexsort((order, group, frame, -score))
            out[VIEWS[v], THRESHOLDS[t], BUCKETS[r][0]] = compute_ap(tp[idx].astype(bool), counts[BUCKETS[r][0]])
        self._raw = (len(self._frames), out)
        return out

    def result(self) -> dict:
        """The AP table (percent, "%.2f"-rounded floats), AB in bytes per frame, and the frame count."""
        raw = self.raw_ap()
        table = {view: {str(thr): {name: round_ap(raw[view, thr, name]) for name, _, _ in BUCKETS}
                        for thr in (0.5, 0.3, 0.7)} for view in VIEWS}
        n = len(self._frames)
        table["ab_bytes"] = float(sum(fr.ab_cost for fr in self._frames) / n) if n else 0.0
        table["frames"] = n
        return table


def evaluate(frames, protocol: str = "dair", car_label: int = CAR_LABEL) -> dict:
    """Score an iterable of (gt_corners, pred_corners, pred_labels, pred_scores, ab_cost) in dataset order."""
    ev = Evaluator(protocol, car_label)
    for frame in frames:
        ev.add_frame(*frame)
    return ev.result()
