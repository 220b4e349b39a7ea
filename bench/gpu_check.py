"""The short check to run whenever a GPU is lent: the CUDA code paths exercised and timed in one process.

1. a `paper` training step (forward + loss + backward + AdamW, batch 1) in fp32 and with --amp (autocast,
   GradScaler for fp16): step time, peak GPU memory, finite loss;
2. the `paper` preset's per-frame time for each half, eager and the exact fast path;
3. online == offline on the device: the node functions (infrastructure half -> feature frame bytes ->
   vehicle half, as the two nodes run them) against the offline model (emiff_core.infer) on synthetic pairs,
   boxes and scores within 1e-4.

    python bench/gpu_check.py --device cuda              # about 2-4 min on one H100
    python bench/gpu_check.py --device cpu --preset tiny --pairs 2   # a smoke run of the script itself

The last line is one JSON object with every number. Nothing here is a test: CI has no GPU.
"""
from __future__ import annotations

import argparse
import json
import sys
import tempfile
import time
from pathlib import Path

import numpy as np
import torch

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))


def sync(dev: torch.device) -> None:
    if dev.type == "cuda":
        torch.cuda.synchronize(dev)


def peak_mb(dev: torch.device) -> float | None:
    return torch.cuda.max_memory_allocated(dev) / 2**20 if dev.type == "cuda" else None


def one_batch(pairs, cfg, dev):
    from emiff_core.data.pipeline import PairDataset, make_collate
    ds = PairDataset(pairs[:1], cfg, train=True)
    return make_collate(cfg.pad_divisor)([ds[0]]).to(dev)


def train_steps(cfg, batch, dev: torch.device, amp: bool, steps: int) -> dict:
    """Median step time of `steps` steps after one warm-up step, fp32 or mixed precision."""
    from emiff_core.device import autocast, make_grad_scaler
    from emiff_core.train_loop import forward_loss, make_model, make_optimizer
    torch.manual_seed(0)
    model = make_model(cfg).to(dev).train()
    opt = make_optimizer(model, 1e-4, 1e-4, 0.1)
    scaler = make_grad_scaler(dev, amp)
    if dev.type == "cuda":
        torch.cuda.reset_peak_memory_stats(dev)
    times, loss = [], float("nan")
    for i in range(steps + 1):
        sync(dev)
        t0 = time.perf_counter()
        with autocast(dev, amp):
            losses = forward_loss(model, model, batch)
        opt.zero_grad(set_to_none=True)
        if scaler is not None:
            scaler.scale(losses["loss"]).backward()
            scaler.unscale_(opt)
        else:
            losses["loss"].backward()
        torch.nn.utils.clip_grad_norm_(model.parameters(), 35.0)
        (scaler.step(opt), scaler.update()) if scaler is not None else opt.step()
        sync(dev)
        if i:
            times.append(time.perf_counter() - t0)
        loss = float(losses["loss"].detach())
    return {"step_s": float(np.median(times)), "loss": loss, "finite": bool(np.isfinite(loss)),
            "peak_mb": peak_mb(dev)}


def node_inputs(pair):
    from emiff_infra_node.core import InfraInput
    from emiff_vehicle_node.core import VehicleInput
    i, v = pair.infra_cam, pair.vehicle_cam
    inf = InfraInput(Path(pair.infra_image).read_bytes(), i.K, (i.width, i.height), i.T_world_cam,
                     int(pair.infra_stamp_us) * 1000)
    veh = VehicleInput(Path(pair.vehicle_image).read_bytes(), v.K, v.T_world_cam, pair.T_world_vehicle_lidar,
                       int(pair.vehicle_stamp_us) * 1000)
    return inf, veh


def frame_times(ck: str, pairs, device: str, fast: bool, repeats: int) -> dict:
    """Per-frame ms (median) of each half through the node functions, and their detections."""
    from emiff_infra_node import core as ic
    from emiff_vehicle_node import core as vc
    dev = torch.device(device)
    cfg, infra = ic.load_model(ck, "", device, fast=fast, warm=True)
    _, vehicle = vc.load_model(ck, "", device, fast=fast, warm=True)
    wire = ic.parse_wire("fp32", False)
    ms_i, ms_v, dets = [], [], []
    for k in range(repeats):
        for pair in pairs:
            inp_i, inp_v = node_inputs(pair)
            sync(dev)
            t0 = time.perf_counter()
            out_i = ic.run_infra(cfg, infra, inp_i, 0, wire)
            sync(dev)
            t1 = time.perf_counter()
            out_v = vc.run_vehicle(cfg, vehicle, inp_v, vc.decode_feature(out_i.frame, cfg))
            sync(dev)
            ms_i.append(1e3 * (t1 - t0))
            ms_v.append(1e3 * (time.perf_counter() - t1))
            if k == 0:
                dets.append(out_v.detections)
    return {"infra_ms_p50": float(np.median(ms_i)), "vehicle_ms_p50": float(np.median(ms_v)), "dets": dets}


def offline(ck: str, pairs, device: str) -> list:
    from emiff_core.data.pipeline import PairDataset, make_collate
    from emiff_core.infer import load_model, predict_batch
    dev = torch.device(device)
    model = load_model(ck, dev)
    ds, collate = PairDataset(pairs, model.cfg, train=False), make_collate(model.cfg.pad_divisor)
    return [predict_batch(model, collate([ds[i]]).to(dev))[0][0] for i in range(len(ds))]


def max_diff(online: list, ref: list) -> float:
    d = 0.0
    for a, b in zip(online, ref):
        if len(a) != len(b):
            return float("inf")
        if len(a):
            d = max(d, float(np.abs(a.boxes - b.boxes).max()), float(np.abs(a.scores - b.scores).max()))
    return d


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--device", default="cuda")
    p.add_argument("--preset", default="paper")
    p.add_argument("--pairs", type=int, default=3, help="synthetic pairs for the frame time and online == offline")
    p.add_argument("--steps", type=int, default=3, help="timed training steps per precision")
    a = p.parse_args()
    from emiff_core.checkpoint import save_checkpoint
    from emiff_core.data import load_pairs
    from emiff_core.model.config import resolve
    from emiff_core.model.detector import EmiffDetector
    from replay.synthetic.dataset import generate
    dev = torch.device(a.device)
    cfg = resolve(a.preset, score_thr=0.05)
    out: dict = {"device": torch.cuda.get_device_name(dev) if dev.type == "cuda" else "cpu",
                 "preset": a.preset, "torch": torch.__version__}
    with tempfile.TemporaryDirectory() as d:
        root = Path(d) / "dair"
        generate(root, max(a.pairs, 2), seed=5, frames_per_scene=max(a.pairs, 2), progress=None)
        pairs = load_pairs(root, split="all")[: a.pairs]
        batch = one_batch(pairs, cfg, dev)
        out["train_fp32"] = train_steps(cfg, batch, dev, amp=False, steps=a.steps)
        if dev.type == "cuda":
            out["train_amp"] = train_steps(cfg, batch, dev, amp=True, steps=a.steps)
            out["amp_speedup"] = out["train_fp32"]["step_s"] / out["train_amp"]["step_s"]
        torch.manual_seed(0)
        model = EmiffDetector(cfg)
        with torch.no_grad():   # untrained, the head scores every anchor ~0.01: spread it so that boxes come out
            torch.nn.init.normal_(model.vehicle.head.conv_cls.weight, std=30.0)
            model.vehicle.head.conv_cls.bias.fill_(-6.0)
        ck = str(save_checkpoint(Path(d) / "ck.pt", model, cfg))
        ref = offline(ck, pairs, a.device)
        for fast in (False, True):
            r = frame_times(ck, pairs, a.device, fast, repeats=2)
            key = "fast" if fast else "eager"
            out[f"frame_{key}"] = {k: v for k, v in r.items() if k != "dets"}
            out[f"online_vs_offline_{key}_max_diff"] = max_diff(r["dets"], ref)
        out["boxes_per_frame"] = float(np.mean([len(x) for x in ref]))
    print(json.dumps(out))
    return 0


if __name__ == "__main__":
    sys.exit(main())
