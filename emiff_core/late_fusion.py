"""Late fusion (LF): the vehicle's and the infrastructure's own detections merged box by box.

Follows OpenDAIRV2X's late fusion (AIR-THU/DAIR-V2X, v2x/models/detection_models/
mmdet3d_anymodel_anymodality_late.py and v2x/models/model_utils/late_fusion_utils.py), in our words:
  * what crosses the link: the infrastructure's boxes (8 corners), scores and labels; its byte count is
    that toolkit's Channel: 8 bytes per number, the 24 corner numbers of a box counted as 7 (a 7-dof box),
    so 56 + 8 + 8 = 72 B per box, and one all-zero dummy box when there is none (72 B);
  * matching: optimal one-to-one assignment (Hungarian) of infrastructure box i to vehicle box j on the
    Euclidean distance of the box centres (mean of the 8 corners), a pair allowed only when
    |c_i - c_j| <= size_i on each axis (x, y, z; size from the corners as the toolkit computes it) and the
    labels agree (always: car only here);
  * merge ("vehicle" perspective, trust "main", retain "all"): a matched pair keeps the vehicle box and the
    vehicle score; an unmatched vehicle box is kept as it is; an unmatched infrastructure box is kept with
    its score x 0.4.
Not done: the toolkit's optional time compensation for VIC-Async (a linear motion fitted to the previous
infrastructure frame's boxes); --async-k here scores the late frame as it comes.

Frames: the project's inf_only detector already works on the vehicle's voxel grid through the pair's
calibration (vehicle_lidar -> infrastructure camera, E_i), so its boxes come out in vehicle_lidar; a pose
error on E_i (validate.perturb_infra_pose) therefore moves the infrastructure boxes as it would move boxes
mapped with a wrong relative pose.
"""
from __future__ import annotations

import numpy as np
import torch

from emiff_core.geometry.boxes import corners_mmdet3d

BYTES_PER_NUMBER = 8                 # the toolkit's Channel counts float64
BYTES_PER_BOX = BYTES_PER_NUMBER * (7 + 1 + 1)   # 7-dof box, score, label = 72 B
UNMATCHED_INFRA_SCORE = 0.4          # BasicFuser retain_type "all": score of a box only the infra saw
_GATED = 1e6                         # cost of a pair the gate forbids (the toolkit's value)


def transmitted_bytes(n_boxes: int) -> int:
    """Bytes of one frame's infrastructure boxes on the link (a dummy box when there is none)."""
    return BYTES_PER_BOX * max(int(n_boxes), 1)


def centre_and_size(corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 8, 3) mmdet3d corners -> centre (N, 3) = mean of the corners, size (N, 3) as the toolkit's
    box2info: mean of edges 1-2 and 5-6, of edges 0-4 and 2-6, and the top-minus-bottom z."""
    c = np.asarray(corners, dtype=np.float64).reshape(-1, 8, 3)
    e = lambda a, b: np.linalg.norm(c[:, a] - c[:, b], axis=-1)   # noqa: E731
    size = np.stack([(e(2, 1) + e(6, 5)) / 2, (e(4, 0) + e(6, 2)) / 2,
                     (c[:, 1, 2] + c[:, 2, 2] + c[:, 5, 2] + c[:, 6, 2]
                      - c[:, 0, 2] - c[:, 3, 2] - c[:, 4, 2] - c[:, 7, 2]) / 4], axis=-1)
    return c.mean(axis=1), size


def hungarian(cost: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Minimum-cost one-to-one assignment of a (R, C) matrix -> (rows, cols), min(R, C) pairs, rows sorted.
    Potentials (Kuhn-Munkres, O(n^2 m)), for the few tens of boxes of a frame."""
    cost = np.asarray(cost, dtype=np.float64)
    flip = cost.shape[0] > cost.shape[1]
    a = cost.T if flip else cost                   # n <= m
    n, m = a.shape
    if n == 0:
        return np.zeros(0, np.int64), np.zeros(0, np.int64)
    u, v = np.zeros(n + 1), np.zeros(m + 1)
    p, way = np.zeros(m + 1, np.int64), np.zeros(m + 1, np.int64)   # p[j]: row (1-based) of column j
    for i in range(1, n + 1):
        p[0], j0 = i, 0
        minv, used = np.full(m + 1, np.inf), np.zeros(m + 1, bool)
        while p[j0] != 0:
            used[j0] = True
            i0 = p[j0]
            free = ~used[1:]
            cur = a[i0 - 1] - u[i0] - v[1:]
            better = free & (cur < minv[1:])
            minv[1:][better] = cur[better]
            way[1:][better] = j0
            cand = np.where(free, minv[1:], np.inf)
            j1 = int(np.argmin(cand)) + 1
            delta = cand[j1 - 1]
            u[p[used]] += delta
            v[used] -= delta
            minv[1:][free] -= delta
            j0 = j1
        while j0:
            j1 = way[j0]
            p[j0] = p[j1]
            j0 = j1
    cols = np.nonzero(p[1:])[0]
    rows = p[1:][cols] - 1
    pairs = (cols, rows) if flip else (rows, cols)
    order = np.argsort(pairs[0], kind="stable")
    return pairs[0][order].astype(np.int64), pairs[1][order].astype(np.int64)


def match(inf_corners: np.ndarray, veh_corners: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """-> (infra indices, vehicle indices) of the accepted pairs (gate: |dc| <= infra size per axis)."""
    ci, si = centre_and_size(inf_corners)
    cv, _ = centre_and_size(veh_corners)
    diff = ci[:, None, :] - cv[None, :, :]                                   # (I, V, 3)
    cost = np.linalg.norm(diff, axis=-1)
    allowed = (np.abs(diff) / np.maximum(si[:, None, :], 1e-9) <= 1).all(axis=-1)
    cost = np.where(allowed, cost, _GATED)
    rows, cols = hungarian(cost)
    keep = cost[rows, cols] < _GATED / 10
    return rows[keep], cols[keep]


def merge(veh_boxes: np.ndarray, veh_scores: np.ndarray, inf_boxes: np.ndarray, inf_scores: np.ndarray,
          unmatched_infra_score: float = UNMATCHED_INFRA_SCORE) -> tuple[np.ndarray, np.ndarray]:
    """Both sides' (N, 7) boxes in vehicle_lidar and (N,) scores -> merged (M, 7) boxes and (M,) scores:
    matched pairs (vehicle box and score), unmatched vehicle boxes, unmatched infra boxes at score x
    unmatched_infra_score (the toolkit's 0.4)."""
    veh_boxes, inf_boxes = (np.asarray(b, np.float64).reshape(-1, 7) for b in (veh_boxes, inf_boxes))
    veh_scores, inf_scores = (np.asarray(s, np.float64).reshape(-1) for s in (veh_scores, inf_scores))
    ii, _ = match(corners_mmdet3d(inf_boxes), corners_mmdet3d(veh_boxes))
    rest = np.setdiff1d(np.arange(len(inf_boxes)), ii)
    boxes = np.concatenate([veh_boxes, inf_boxes[rest]], axis=0)
    scores = np.concatenate([veh_scores, inf_scores[rest] * unmatched_infra_score])
    return boxes, scores


def move_boxes(boxes: np.ndarray, M: np.ndarray) -> np.ndarray:
    """(N, 7) boxes in one vehicle_lidar frame, M (4, 4) = that frame -> another (inv(T_world<-new) ·
    T_world<-old) -> the boxes in the other: centres moved, yaw turned by M's rotation about z (a 7-dof box
    stays upright). M exactly the identity (the roadside used the vehicle's own pose) returns them unchanged."""
    boxes = np.asarray(boxes, np.float64).reshape(-1, 7)
    M = np.asarray(M, np.float64)
    if np.array_equal(M, np.eye(4)):
        return boxes.copy()
    out = boxes.copy()
    out[:, :3] = boxes[:, :3] @ M[:3, :3].T + M[:3, 3]
    out[:, 6] = boxes[:, 6] + np.arctan2(M[1, 0], M[0, 0])
    return out


@torch.no_grad()
def predict_late_fusion(veh_model, inf_model, pairs, device, out_dir=None, pose_noise_m: float = 0.0,
                        seed: int = 0, progress: bool = True,
                        unmatched_infra_score: float = UNMATCHED_INFRA_SCORE) -> dict:
    """Run a veh_only and an inf_only detector on `pairs`, merge per frame; -> the evaluator's dict
    {vehicle_id: (corners, labels, scores, ab_bytes)}; out_dir: also write the result JSONs."""
    from dataclasses import replace

    from emiff_core.data.pipeline import PairDataset, make_collate
    from emiff_core.infer import predict_batch
    from emiff_core.results import write_results
    from emiff_core.validate import CAR_LABEL, FrameProgress, perturb_infra_pose
    if veh_model.cfg.variant != "veh_only" or inf_model.cfg.variant != "inf_only":
        raise ValueError(f"late fusion needs a veh_only and an inf_only checkpoint, got "
                         f"{veh_model.cfg.variant!r} and {inf_model.cfg.variant!r}")
    ds_v, ds_i = PairDataset(pairs, veh_model.cfg, train=False), PairDataset(pairs, inf_model.cfg, train=False)
    col_v, col_i = make_collate(veh_model.cfg.pad_divisor), make_collate(inf_model.cfg.pad_divisor)
    bar, results = FrameProgress(len(pairs), "late fusion", enabled=progress), {}
    for k in range(len(pairs)):
        bv, bi = col_v([ds_v[k]]).to(device), col_i([ds_i[k]]).to(device)
        if pose_noise_m > 0:
            bi.inf = replace(bi.inf, E=perturb_infra_pose(bi.inf.E, pose_noise_m, np.random.default_rng([seed, k])))
        dv, di = predict_batch(veh_model, bv)[0][0], predict_batch(inf_model, bi)[0][0]
        boxes, scores = merge(dv.boxes, dv.scores, di.boxes, di.scores, unmatched_infra_score)
        ab = transmitted_bytes(len(di))
        if out_dir is not None:
            write_results(out_dir, bv.vehicle_ids[0], boxes, scores, ab)
        corners = corners_mmdet3d(boxes) if len(boxes) else np.zeros((0, 8, 3))
        results[bv.vehicle_ids[0]] = (corners, np.full(len(boxes), CAR_LABEL), scores, float(ab))
        bar.update(k + 1)
    return results
