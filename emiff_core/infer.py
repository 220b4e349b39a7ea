"""Offline inference on a split: checkpoint -> one DAIR-V2X result JSON per vehicle frame.

Test pipeline (spec/emiff_model.md §1: resize to image_size, no flip), the model as trained (InfraHalf ->
simulated wire -> VehicleHalf), boxes after rotated NMS. `ab_cost` is what crosses the link per frame:
the f_T tensor in the wire dtype plus its int8 scales (32,640 B fp32 for the paper preset, §3); 0 when
no infrastructure feature is used (veh_only, or --no-infra: the vehicle-only fallback of a fused model).

    python -m emiff_core.infer --checkpoint ck.pt --data ROOT --split val --out results/
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch
from torch import Tensor

from emiff_core.checkpoint import load_checkpoint
from emiff_core.data.pipeline import Batch, PairDataset, make_collate
from emiff_core.device import DEVICE_CHOICES, pick_device
from emiff_core.model.detections import Detections
from emiff_core.model.detector import EmiffDetector, parse_wire

_WIRE_ITEMSIZE = {None: 4, "fp16": 2, "int8": 1}
_SCALE_BYTES = 4  # one float32 per int8 scale (msg_codec feature frame)


def transmitted_bytes(f_T: Tensor, wire: str | tuple[str, str] | None) -> int:
    """Bytes of one frame's f_T (C, h, w) on the link: tensor in the wire dtype plus int8 scales.
    wire: a name ('int8-per-channel') or EmiffDetector.wire (('int8', 'per-channel'), None for fp32)."""
    mode = parse_wire(wire) if isinstance(wire, str) or wire is None else wire
    dtype, quant = (None, "none") if mode is None else mode
    C = f_T.shape[0]
    n_scales = {"none": 0, "per-tensor": 1, "per-channel": C}[quant]
    return f_T.numel() * _WIRE_ITEMSIZE[dtype] + n_scales * _SCALE_BYTES


def load_model(checkpoint, device: torch.device, wire: str | None = None, fast: bool = False,
               bf16: bool = False) -> EmiffDetector:
    """A detector from a checkpoint (weights_only), in eval mode on `device`. checkpoint None: the shipped default.
    fast: both halves through the exact fast path the nodes run (emiff_core/model/accelerate.py); bf16 (with
    fast): the conv-heavy modules in bf16, not exact (emiff_core/model/bf16.py)."""
    cfg, state, _ = load_checkpoint(checkpoint)
    model = EmiffDetector(cfg, wire=wire)
    model.load_state_dict(state)
    model = model.to(device).eval()
    if fast:
        from emiff_core.model.accelerate import FastOptions, accelerate
        opts = FastOptions(bf16=bf16)
        if model.infra is not None:
            model.infra = accelerate(model.infra, opts)
        model.vehicle = accelerate(model.vehicle, opts)
    elif bf16:
        raise ValueError("bf16 needs the fast path: drop --no-fast")
    return model


@torch.no_grad()
def predict_batch(model: EmiffDetector, batch: Batch, no_infra: bool = False) -> tuple[list[Detections], list[int]]:
    """-> per frame Detections and transmitted bytes (0 without an infrastructure feature)."""
    B = batch.veh_img.shape[0]
    use_infra = model.cfg.use_infra and not no_infra
    if no_infra and not model.cfg.use_vehicle:
        raise ValueError("--no-infra with variant 'inf_only': nothing left to detect with")
    f_T = model.transmit(batch.inf_img) if use_infra else None                  # (B, c, h, w)
    v = model.cfg.use_vehicle
    out = model.vehicle(batch.veh_img if v else None, batch.veh if v else None, f_T,
                        batch.inf if f_T is not None else None)
    ab = [transmitted_bytes(f_T[b], model.wire) if f_T is not None else 0 for b in range(B)]
    return model.predict(out), ab


def predict_split(checkpoint, root, split: str = "val", split_file=None, out_dir="results", device="auto",
                  wire: str | None = None, no_infra: bool = False, limit: int | None = None, fast: bool = True,
                  bf16: bool = False) -> Path:
    """Run `checkpoint` on every pair of `split` and write OUT_DIR/{vehicle_id}.json (results.py). -> out_dir."""
    from emiff_core.data import load_pairs
    from emiff_core.results import write_results
    dev = pick_device(device) if isinstance(device, str) else torch.device(device)
    model = load_model(checkpoint, dev, wire, fast, bf16)
    pairs = load_pairs(root, split=split, split_file=split_file, limit=limit)
    ds = PairDataset(pairs, model.cfg, train=False)
    collate = make_collate(model.cfg.pad_divisor)
    out_dir = Path(out_dir)
    out_dir.mkdir(parents=True, exist_ok=True)
    for i in range(len(ds)):
        batch = collate([ds[i]]).to(dev)
        dets, ab = predict_batch(model, batch, no_infra)
        write_results(out_dir, batch.vehicle_ids[0], dets[0].boxes, dets[0].scores, ab[0])
    return out_dir


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="python -m emiff_core.infer", description="checkpoint -> result JSONs of a split")
    p.add_argument("--checkpoint", default=None, help="default: the shipped lite checkpoint")
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--split-file", default=None)
    p.add_argument("--out", default="results")
    p.add_argument("--device", choices=DEVICE_CHOICES, default="auto")
    p.add_argument("--wire", default=None, help="fp32, fp16, int8-per-tensor, int8-per-channel")
    p.add_argument("--no-infra", action="store_true", help="score the vehicle-only fallback (f_T None, ab_cost 0)")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--fast", action=argparse.BooleanOptionalAction, default=True,
                   help="the exact fast path (BN folding, channels_last, jit; equal to eager within 1e-4), default on")
    p.add_argument("--bf16", action="store_true", help="conv-heavy modules in bf16 (faster, NOT exact: AP changes)")
    a = p.parse_args(argv)
    from emiff_core.data.errors import DatasetError
    try:
        out = predict_split(a.checkpoint, a.data, a.split, a.split_file, a.out, a.device, a.wire, a.no_infra, a.limit,
                            a.fast, a.bf16)
    except (ValueError, OSError, DatasetError) as e:
        print(f"emiff infer: {e}", file=sys.stderr)
        return 1
    print(out)
    return 0


if __name__ == "__main__":
    sys.exit(main())
