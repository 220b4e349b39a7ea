"""Offline inference on a split: checkpoint -> one DAIR-V2X result JSON per vehicle frame.

Test pipeline (docs/model.md#input-and-schedule: resize to image_size, no flip), the model as trained (InfraHalf ->
simulated wire -> VehicleHalf), boxes after rotated NMS. `ab_cost` is what crosses the link per frame:
the f_T tensor in the wire dtype plus its int8 scales (32,640 B fp32 for the paper preset, docs/model.md#fc-feature-compressor); 0 when
no infrastructure feature is used (veh_only, or --no-infra: the vehicle-only fallback of a fused model).

    emiff eval --checkpoint ck.pt --data ROOT --split val --out results/   (emiff_cli/eval_cmd.py)
"""
from __future__ import annotations

from pathlib import Path

import torch

from emiff_core.checkpoint import load_checkpoint
from emiff_core.data.pipeline import Batch, PairDataset, make_collate
from emiff_core.device import pick_device
from emiff_core.model.detections import Detections
from emiff_core.model.detector import EmiffDetector

def load_model(checkpoint, device: torch.device, wire: str | None = None, fast: bool = False,
               bf16: bool = False) -> EmiffDetector:
    """A detector from a checkpoint (weights_only), in eval mode on `device`. checkpoint None: the shipped default.
    fast: both halves through the exact fast path the nodes run (emiff_core/model/accelerate.py); bf16 (with
    fast): the conv-heavy modules in bf16, not exact (emiff_core/model/bf16.py)."""
    cfg, state, _ = load_checkpoint(checkpoint)
    model = EmiffDetector(cfg, wire=wire)
    try:
        model.load_state_dict(state)
    except RuntimeError as e:   # missing / unexpected / mis-shaped tensors
        from emiff_core.checkpoint import CheckpointError
        raise CheckpointError(f"{checkpoint or 'shipped checkpoint'}: weights do not fit the config "
                              f"({' '.join(str(e).split())[:300]})") from None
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
    ab = [model.wire.tensor_bytes(tuple(f_T[b].shape)) if f_T is not None else 0 for b in range(B)]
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
