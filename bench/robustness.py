"""AP versus time asynchrony (VIC-Async-k) and versus pose error (sigma of an x/y translation, metres).

    .venv/bin/python bench/robustness.py --data data/synth --split val \
        --checkpoint emiff=emiff_core/checkpoints/lite_synthetic.pt [--checkpoint emiff_b=runs/.../best.pt ...] \
        [--async-k 0 1 2 3] [--pose-noise-m 0 0.5 1 2] [--limit N] [--out runs/robustness]

Async-k pairs vehicle frame i with infrastructure frame i-k (the reader drops pairs whose i-k is before its
batch start, so each k is scored on its own frame set, as VIC-Async is). Pose noise: emiff_core/validate.py
(E_i @ T(n), n ~ N(0, sigma^2) per axis and frame, seed 0). Writes OUT/robustness.json, .md and .png (two panels).
"""
from __future__ import annotations

import argparse
import json
import sys
from pathlib import Path

import cv2
import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))


def measure(name: str, ck: str, data: str, split: str, limit, ks, sigmas, device, fallback: bool = False) -> list[dict]:
    from emiff_core.data import load_pairs
    from emiff_core.infer import load_model
    from emiff_core.validate import evaluate_model
    model = load_model(ck, device)
    rows = []
    for k in ks:
        pairs = load_pairs(data, split=split, async_k=k, limit=limit)
        res = evaluate_model(model, pairs, device, progress=False)
        rows.append({"model": name, "axis": "async_k", "value": k, "frames": res["frames"],
                     "ap_3d_0.5": res["3d"]["0.5"]["overall"], "ap_bev_0.5": res["bev"]["0.5"]["overall"]})
        print(rows[-1], file=sys.stderr)
    pairs = load_pairs(data, split=split, limit=limit)
    if fallback:    # the floor: the same weights without any infrastructure feature (emiff eval --no-infra)
        res = evaluate_model(model, pairs, device, progress=False, no_infra=True)
        rows.append({"model": name, "axis": "no_infra", "value": 0, "frames": res["frames"],
                     "ap_3d_0.5": res["3d"]["0.5"]["overall"], "ap_bev_0.5": res["bev"]["0.5"]["overall"]})
        print(rows[-1], file=sys.stderr)
    for s in sigmas:
        res = evaluate_model(model, pairs, device, progress=False, pose_noise_m=s)
        rows.append({"model": name, "axis": "pose_noise_m", "value": s, "frames": res["frames"],
                     "ap_3d_0.5": res["3d"]["0.5"]["overall"], "ap_bev_0.5": res["bev"]["0.5"]["overall"]})
        print(rows[-1], file=sys.stderr)
    return rows


def table(rows: list[dict]) -> str:
    lines = ["| model | axis | value | frames | AP_3D@0.5 | AP_BEV@0.5 |", "|---|---|---:|---:|---:|---:|"]
    lines += [f"| {r['model']} | {r['axis']} | {r['value']:g} | {r['frames']} | {r['ap_3d_0.5']:.2f} | "
              f"{r['ap_bev_0.5']:.2f} |" for r in rows]
    return "\n".join(lines)


def curve(rows: list[dict], name: str, axis: str) -> tuple[np.ndarray, np.ndarray]:
    """One model's AP_BEV@0.5 against one axis -> (x (N,), y (N,)). The pose curve starts at sigma = 0 with the
    k = 0 row when it has no sigma = 0 row of its own: k = 0 is the same frames without any noise."""
    sel = [r for r in rows if r["model"] == name and r["axis"] == axis]
    sync = [r for r in rows if r["model"] == name and r["axis"] == "async_k" and r["value"] == 0]
    if axis == "pose_noise_m" and sync and not any(r["value"] == 0 for r in sel):
        sel = sync + sel
    return np.array([r["value"] for r in sel], float), np.array([r["ap_bev_0.5"] for r in sel], float)


def draw(rows: list[dict], path: Path) -> None:
    from emiff_core.curves import plot_lines
    panels = []
    for axis, xlabel in (("async_k", "k (frames of delay)"), ("pose_noise_m", "sigma (m)")):
        series = [(f"{name} BEV@0.5", *curve(rows, name, axis)) for name in dict.fromkeys(r["model"] for r in rows)]
        panels.append(plot_lines(series, f"AP_BEV@0.5 vs {axis}", xlabel, "AP %"))
    cv2.imwrite(str(path), np.concatenate(panels, axis=1))


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", action="append", required=True, metavar="NAME=PATH")
    p.add_argument("--async-k", type=int, nargs="*", default=[0, 1, 2, 3])
    p.add_argument("--pose-noise-m", type=float, nargs="*", default=[0.0, 0.5, 1.0, 2.0])
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--fallback", action="store_true", help="also score the vehicle-only fallback (no infra feature)")
    p.add_argument("--out", default="runs/robustness")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for item in a.checkpoint:
        name, sep, ck = item.partition("=")
        if not sep:
            p.error(f"--checkpoint {item!r}: expected NAME=PATH")
        rows += measure(name, ck, a.data, a.split, a.limit, a.async_k, a.pose_noise_m, torch.device(a.device),
                        a.fallback)
        (out / "robustness.json").write_text(json.dumps(rows, indent=1))
    (out / "robustness.md").write_text(table(rows) + "\n")
    draw(rows, out / "robustness.png")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
