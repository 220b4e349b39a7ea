"""Training curves as PNG, drawn with OpenCV (no plotting library): loss per step, val AP per epoch.

`write_curves(run_dir)` reads RUN/metrics.jsonl (one record per step) and RUN/val.jsonl (one per validation)
and writes RUN/curves.png; `emiff train` calls it after every epoch. `plot_lines` is the small chart routine
that bench/compression_curve.py uses too (log x optional).
"""
from __future__ import annotations

import json
import math
from pathlib import Path

import cv2
import numpy as np

W, H, M = 640, 360, 56          # image size and margin in pixels
COLORS = [(200, 80, 30), (40, 150, 40), (30, 30, 200), (150, 40, 150), (20, 140, 200), (90, 90, 90)]


def _ticks(lo: float, hi: float, log: bool) -> list[float]:
    if log:
        return [10.0 ** e for e in range(math.floor(math.log10(lo)), math.ceil(math.log10(hi)) + 1)]
    step = 10 ** math.floor(math.log10(max(hi - lo, 1e-12))) / 2
    while (hi - lo) / step > 8:
        step *= 2
    return list(np.arange(math.ceil(lo / step) * step, hi + step * 1e-9, step))


def plot_lines(series: list[tuple[str, np.ndarray, np.ndarray]], title: str, xlabel: str, ylabel: str,
               log_x: bool = False, markers: list[tuple[str, np.ndarray, np.ndarray]] = ()) -> np.ndarray:
    """series/markers: (label, x (N,), y (N,)); lines for series, hollow squares for markers -> BGR (H, W, 3)."""
    img = np.full((H, W, 3), 255, np.uint8)
    pts = [(np.asarray(x, float), np.asarray(y, float)) for _, x, y in list(series) + list(markers)]
    xs = np.concatenate([x for x, _ in pts]) if pts else np.zeros(1)
    ys = np.concatenate([y for _, y in pts]) if pts else np.zeros(1)
    ok = np.isfinite(xs) & np.isfinite(ys) & ((xs > 0) if log_x else True)
    xs, ys = (xs[ok], ys[ok]) if ok.any() else (np.array([1.0]), np.array([0.0]))
    fx = np.log10 if log_x else (lambda v: v)
    x0, x1 = fx(xs.min()), fx(xs.max())
    y0, y1 = float(ys.min()), float(ys.max())
    x0, x1 = (x0 - 0.5, x1 + 0.5) if x1 - x0 < 1e-9 else (x0, x1)
    pad = max((y1 - y0) * 0.08, 1e-6)
    y0, y1 = y0 - pad, y1 + pad
    legend_px = 16 * (len(series) + len(markers)) + 8    # keep the legend above the data, top right
    f = min(legend_px / (H - 2 * M), 0.5)
    y1 += (y1 - y0) * f / (1 - f)

    def px(x, y):
        u = M + (fx(np.asarray(x, float)) - x0) / (x1 - x0) * (W - 2 * M)
        v = H - M - (np.asarray(y, float) - y0) / (y1 - y0) * (H - 2 * M)
        return np.stack([u, v], -1).round().astype(np.int32)

    cv2.rectangle(img, (M, M), (W - M, H - M), (0, 0, 0), 1)
    font = cv2.FONT_HERSHEY_SIMPLEX
    for t in _ticks(10 ** x0 if log_x else x0, 10 ** x1 if log_x else x1, log_x):
        if (fx(t) - x0) * (fx(t) - x1) <= 0:
            u = int(px(t, y0)[0])
            cv2.line(img, (u, H - M), (u, H - M + 4), (0, 0, 0), 1)
            cv2.putText(img, f"{t:g}", (u - 14, H - M + 18), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for t in _ticks(y0, y1, False):
        v = int(px(10 ** x0 if log_x else x0, t)[1])
        cv2.line(img, (M - 4, v), (M, v), (0, 0, 0), 1)
        cv2.putText(img, f"{t:g}", (4, v + 4), font, 0.38, (0, 0, 0), 1, cv2.LINE_AA)
    for k, (label, x, y) in enumerate(series):
        p = px(x, y)
        c = COLORS[k % len(COLORS)]
        if len(p) > 1:
            cv2.polylines(img, [p.reshape(-1, 1, 2)], False, c, 2, cv2.LINE_AA)
        for q in p:
            cv2.circle(img, tuple(int(v) for v in q), 3, c, -1, cv2.LINE_AA)
        cv2.putText(img, label, (W - M - 200, M + 16 + 16 * k), font, 0.42, c, 1, cv2.LINE_AA)
    for k, (label, x, y) in enumerate(markers):
        c = COLORS[(len(series) + k) % len(COLORS)]
        for q in px(x, y):
            u, v = int(q[0]), int(q[1])
            cv2.rectangle(img, (u - 4, v - 4), (u + 4, v + 4), c, 2)
        cv2.putText(img, label, (W - M - 200, M + 16 + 16 * (len(series) + k)), font, 0.42, c, 1, cv2.LINE_AA)
    cv2.putText(img, title, (M, M - 12), font, 0.5, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, xlabel + (" (log)" if log_x else ""), (W // 2 - 40, H - 12), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    cv2.putText(img, ylabel, (4, M - 28), font, 0.42, (0, 0, 0), 1, cv2.LINE_AA)
    return img


def _jsonl(path: Path) -> list[dict]:
    return [json.loads(line) for line in path.read_text().splitlines() if line.strip()] if path.exists() else []


def write_curves(run_dir: Path | str) -> Path:
    """RUN/curves.png: training loss (mean per 1/20 of the run) on the left, val AP (3D, BEV @0.5) right."""
    run = Path(run_dir)
    steps = _jsonl(run / "metrics.jsonl")
    vals = _jsonl(run / "val.jsonl")
    s = np.array([r["step"] for r in steps], float)
    loss = np.array([r["loss"] for r in steps], float)
    n = max(1, len(s) // 20)
    k = len(s) // n * n
    left = plot_lines([("loss", s[:k].reshape(-1, n).mean(1), loss[:k].reshape(-1, n).mean(1))] if k else [],
                      "training loss", "step", "loss")
    ep = np.array([r["epoch"] for r in vals], float)
    right = plot_lines([(name, ep, np.array([r[key] for r in vals], float))
                        for name, key in (("AP_3D@0.5", "car_3d_0.5"), ("AP_BEV@0.5", "car_bev_0.5"))] if vals else [],
                       "val AP (overall)", "epoch", "AP %")
    path = run / "curves.png"
    cv2.imwrite(str(path), np.concatenate([left, right], axis=1))
    return path
