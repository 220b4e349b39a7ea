"""Training step time and peak memory per preset on this CPU; prints a markdown table.

Each preset runs in its own process (so ru_maxrss is that preset's peak) under an address-space limit
(--mem-limit-gb), so a preset that does not fit fails with MemoryError instead of starving the machine.
A step = forward + loss + backward + grad clip + AdamW, batch 1, on a synthetic 1920x1080 pair through
the training pipeline's resize/normalise/pad (data loading is not timed).

    .venv/bin/python bench/bench_train.py                  # tiny, lite, paper
    .venv/bin/python bench/bench_train.py --presets tiny --steps 5
"""
from __future__ import annotations

import argparse
import json
import resource
import subprocess
import sys
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def _fake_batch(cfg):
    """A DAIR-like pair (1920x1080, K of a DAIR camera) with three GT cars, at the mid training scale."""
    import numpy as np
    from emiff_core.data.pipeline import FrameSample, make_collate, resize_normalize
    rng = np.random.default_rng(0)
    K = np.array([[2183.4, 0, 940.6], [0, 2329.3, 567.6], [0, 0, 1]])
    E_v = np.eye(4)
    E_v[:3, :3] = [[0, -1, 0], [0, 0, -1], [1, 0, 0]]   # vehicle_lidar -> optical
    E_v[:3, 3] = [0, 1.5, 0]
    E_i = E_v.copy()
    E_i[:3, 3] = [2.0, 5.0, -20.0]
    imgs = []
    lo, hi = cfg.train_scales
    target = ((lo[0] + hi[0]) // 2, (lo[1] + hi[1]) // 2)
    for _ in range(2):
        bgr = rng.integers(0, 255, (1080, 1920, 3), dtype=np.uint8)
        imgs.append(resize_normalize(bgr, target, flip=False))
    gt = np.array([[15.0, 2.0, -0.8, 4.2, 1.8, 1.5, 0.1], [30.0, -4.0, -0.8, 4.5, 1.9, 1.6, 1.6],
                   [45.0, 6.0, -0.8, 4.0, 1.7, 1.5, -0.4]])
    s = FrameSample("000000", imgs[0][0], imgs[1][0], imgs[0][1], imgs[1][1], False, K, K, E_v, E_i, gt)
    return make_collate(cfg.pad_divisor)([s])


def child(preset: str, steps: int, mem_limit_gb: float) -> dict:
    lim = int(mem_limit_gb * 2**30)
    resource.setrlimit(resource.RLIMIT_AS, (lim, lim))
    import torch
    from emiff_core.model.config import resolve
    from emiff_core.train_loop import forward_loss, make_model, make_optimizer
    cfg = resolve(preset)
    torch.manual_seed(0)
    model = make_model(cfg).train()
    opt = make_optimizer(model, 1e-4, 1e-4, 0.1)
    batch = _fake_batch(cfg)
    times = []
    for i in range(steps + 1):  # the first step (allocator warm-up) is not timed
        t0 = time.perf_counter()
        losses = forward_loss(model, model, batch)
        opt.zero_grad(set_to_none=True)
        losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        opt.step()
        if i:
            times.append(time.perf_counter() - t0)
    times.sort()
    return {"preset": preset, "params_M": sum(p.numel() for p in model.parameters()) / 1e6,
            "input": "x".join(map(str, batch.veh_img.shape[2:][::-1])), "grid": "x".join(map(str, cfg.n_voxels)),
            "step_s": times[len(times) // 2], "steps": steps,
            "peak_rss_MB": resource.getrusage(resource.RUSAGE_SELF).ru_maxrss / 1024,
            "threads": torch.get_num_threads()}


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--presets", default="tiny,lite,paper")
    p.add_argument("--steps", type=int, default=3, help="timed steps per preset (paper: 1)")
    p.add_argument("--mem-limit-gb", type=float, default=12.0)
    p.add_argument("--timeout-s", type=float, default=1800)
    p.add_argument("--child", default=None, help=argparse.SUPPRESS)
    a = p.parse_args()
    if a.child:
        print(json.dumps(child(a.child, a.steps, a.mem_limit_gb)))
        return 0
    rows = []
    for preset in a.presets.split(","):
        steps = 1 if preset == "paper" else a.steps
        cmd = [sys.executable, __file__, "--child", preset, "--steps", str(steps), "--mem-limit-gb", str(a.mem_limit_gb)]
        try:
            r = subprocess.run(cmd, capture_output=True, text=True, timeout=a.timeout_s)
            ok = r.returncode == 0
            why = "" if ok else (r.stderr.strip().splitlines() or [f"exit {r.returncode}"])[-1][:120]
        except subprocess.TimeoutExpired:
            ok, why = False, f"no step within {a.timeout_s:.0f} s"
        rows.append(json.loads(r.stdout.strip().splitlines()[-1]) if ok else {"preset": preset, "error": why})
        print(f"done {preset}", file=sys.stderr)
    print("| preset | params (M) | padded input (WxH) | grid (XxYxZ) | step (s, median) | peak RSS (MB) | threads |")
    print("|---|---|---|---|---|---|---|")
    for r in rows:
        if "error" in r:
            print(f"| {r['preset']} | - | - | - | did not run: {r['error']} | - | - |")
        else:
            print(f"| {r['preset']} | {r['params_M']:.2f} | {r['input']} | {r['grid']} | {r['step_s']:.2f} "
                  f"(n={r['steps']}) | {r['peak_rss_MB']:.0f} | {r['threads']} |")
    return 0


if __name__ == "__main__":
    sys.exit(main())
