"""Bench: the vectorised evaluator (emiff_core/evaluate.py) against the plain-loop reference
(bench/eval_reference.py) on synthetic DAIR-V2X-C-val-sized data: speed and equality of every AP.

    .venv/bin/python bench/bench_eval.py [--frames 1783] [--ref-frames 40] [--seed 0]

Synthetic frames: a vehicle pose in world (translations in the thousands of metres, slight roll/pitch),
~20 world-vertical GT cars per frame across and beyond the 0-100 m range, ~30 predictions (noisy copies of
most GT, scores with 3 decimals so that ties occur, plus false positives and a few non-car labels).
The reference recomputes every IoU per (view, threshold, bucket), as the official tool does, so it runs on
the first --ref-frames frames; its full-split time is extrapolated linearly (the work is per frame).
"""
from __future__ import annotations

import argparse
import math
import sys
import time
from pathlib import Path

import numpy as np

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))
sys.path.insert(0, str(Path(__file__).resolve().parent))

from eval_reference import reference_raw_ap  # noqa: E402

from emiff_core.evaluate import BUCKETS, THRESHOLDS, VIEWS, Evaluator  # noqa: E402
from emiff_core.geometry.boxes import corners_dair, corners_mmdet3d  # noqa: E402
from emiff_core.geometry.transforms import make_T, rotation_zyx, transform_points  # noqa: E402


def synthetic_frame(rng: np.random.Generator, n_gt: int = 20, n_fp: int = 12) -> dict:
    """One frame in the reference's dict form (see bench/eval_reference.py)."""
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


def _compare(a: dict, b: dict) -> tuple[int, float]:
    """-> (number of keys whose "%.2f" differs, max |raw difference|)."""
    bad, worst = 0, 0.0
    for key in a:
        x, y = a[key], b[key]
        if ("%.2f" % (100 * x)) != ("%.2f" % (100 * y)):
            bad += 1
        if not (math.isnan(x) and math.isnan(y)):
            worst = max(worst, abs(x - y))
    return bad, worst


def main(argv: list[str] | None = None) -> int:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--frames", type=int, default=1783)
    ap.add_argument("--ref-frames", type=int, default=40)
    ap.add_argument("--seed", type=int, default=0)
    args = ap.parse_args(argv)
    frames = synthetic_frames(args.frames, args.seed)
    n_gt = sum(len(f["gt_corners_world"]) for f in frames)
    n_pr = sum(len(f["pred_scores"]) for f in frames)
    print(f"{args.frames} synthetic frames: {n_gt / args.frames:.1f} GT and {n_pr / args.frames:.1f} predictions per frame")
    tables = {}
    for protocol in ("dair", "emiff"):
        t0 = time.perf_counter()
        raw, table = vectorised_raw_ap(frames, protocol)
        tables[protocol] = table
        t_vec = time.perf_counter() - t0
        sub = frames[:args.ref_frames]
        raw_sub, _ = vectorised_raw_ap(sub, protocol)
        t0 = time.perf_counter()
        ref = reference_raw_ap(sub, protocol)
        t_ref = time.perf_counter() - t0
        bad, worst = _compare(raw_sub, ref)
        per_frame = t_ref / max(len(sub), 1)
        print(f"[{protocol}] vectorised, all {args.frames} frames: {t_vec:.2f} s   "
              f"AP3D@0.5 overall {table['3d']['0.5']['overall']:.2f}  APBEV@0.5 {table['bev']['0.5']['overall']:.2f}")
        print(f"[{protocol}] reference loop, first {len(sub)} frames: {t_ref:.1f} s ({per_frame:.2f} s/frame) -> "
              f"{per_frame * args.frames / 60:.1f} min extrapolated to {args.frames} frames "
              f"(x{per_frame * args.frames / max(t_vec, 1e-9):.0f} slower)")
        print(f"[{protocol}] equality on the {len(sub)}-frame subset: {len(ref) - bad}/{len(ref)} of "
              f"(view, threshold, bucket) APs identical to 2 decimals; max |raw AP difference| {worst:.3g}")
    table = tables["dair"]
    for view in VIEWS:
        print(f"dair AP_{view} (all frames, overall/0-30/30-50/50-100): " + "  ".join(
            f"{thr}:{'/'.join(f'{table[view][str(thr)][b[0]]:.2f}' for b in BUCKETS)}" for thr in THRESHOLDS))
    return 0


if __name__ == "__main__":
    sys.exit(main())
