"""Synthetic DAIR-V2X-C-val-like frames in the reference's dict form (tests/core/eval_reference.py), and the
vectorised evaluator run on them: shared by tests/core/test_evaluate.py and bench/bench_eval.py."""
from __future__ import annotations

import math

import numpy as np

from emiff_core.evaluate import Evaluator
from emiff_core.geometry.boxes import corners_dair, corners_mmdet3d
from emiff_core.geometry.transforms import make_T, rotation_zyx, transform_points


def synthetic_frame(rng: np.random.Generator, n_gt: int = 20, n_fp: int = 12) -> dict:
    """One frame in the reference's dict form (see tests/core/eval_reference.py)."""
    T = make_T(rotation_zyx(rng.uniform(-np.pi, np.pi), *rng.normal(0, 0.01, 2)),
               [rng.uniform(2000, 3000), rng.uniform(1000, 2000), rng.uniform(10, 30)])
    G = int(rng.integers(max(n_gt - 8, 0), n_gt + 9))
    gt = np.stack([rng.uniform(-10, 110, G), rng.uniform(-45, 45, G), rng.normal(-1.0, 0.6, G),
                   rng.uniform(3.5, 5.0, G), rng.uniform(1.6, 2.0, G), rng.uniform(1.4, 2.0, G),
                   rng.uniform(-np.pi, np.pi, G)], axis=1)                   # (G, 7) in vehicle_lidar
    # world-vertical GT: centre mapped to world, yaw composed with the pose's heading
    world_boxes = gt.copy()
    world_boxes[:, :3] = transform_points(T, gt[:, :3])
    world_boxes[:, 6] += math.atan2(T[1, 0], T[0, 0])
    gt_world = corners_dair(world_boxes)                                     # (G, 8, 3)
    hit = rng.random(G) < 0.85
    noisy = gt[hit].copy()
    noisy[:, :2] += rng.normal(0, 0.25, (len(noisy), 2))
    noisy[:, 2] += rng.normal(0, 0.1, len(noisy))
    noisy[:, 3:6] *= rng.normal(1, 0.04, (len(noisy), 3))
    noisy[:, 6] += rng.normal(0, 0.08, len(noisy))
    F = int(rng.integers(n_fp // 2, n_fp + n_fp // 2 + 1))
    fp = np.stack([rng.uniform(-5, 105, F), rng.uniform(-42, 42, F), rng.normal(-1.0, 0.6, F),
                   rng.uniform(3.5, 5.0, F), rng.uniform(1.6, 2.0, F), rng.uniform(1.4, 2.0, F),
                   rng.uniform(-np.pi, np.pi, F)], axis=1)
    boxes = np.concatenate([noisy, fp])
    scores = np.round(np.concatenate([rng.uniform(0.3, 1.0, len(noisy)), rng.uniform(0.0, 0.7, F)]), 3)
    labels = np.where(rng.random(len(boxes)) < 0.05, 0, 2)
    perm = rng.permutation(len(boxes))
    return {"gt_corners_world": gt_world, "T_world_vehicle_lidar": T, "pred_corners": corners_mmdet3d(boxes[perm]),
            "pred_labels": labels[perm], "pred_scores": scores[perm], "ab_cost": float(rng.integers(0, 2000))}


def synthetic_frames(n: int, seed: int = 0) -> list[dict]:
    rng = np.random.default_rng(seed)
    return [synthetic_frame(rng) for _ in range(n)]


def vectorised_raw_ap(frames: list[dict], protocol: str = "dair") -> tuple[dict, dict]:
    ev = Evaluator(protocol)
    for fr in frames:
        gt_veh = transform_points(np.linalg.inv(fr["T_world_vehicle_lidar"]), fr["gt_corners_world"])
        ev.add_frame(gt_veh, fr["pred_corners"], fr["pred_labels"], fr["pred_scores"], fr["ab_cost"])
    return ev.raw_ap(), ev.result()
