"""Bench: the vectorised evaluator (emiff_core/evaluate.py) against the plain-loop reference
(tests/core/eval_reference.py) on synthetic DAIR-V2X-C-val-sized data: speed and equality of every AP.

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


sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere in the repository

from emiff_core.evaluate import BUCKETS, THRESHOLDS, VIEWS  # noqa: E402
from tests.core.eval_frames import synthetic_frames, vectorised_raw_ap  # noqa: E402  (the test oracle's data)
from tests.core.eval_reference import reference_raw_ap  # noqa: E402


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
