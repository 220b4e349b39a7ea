"""AP of a checkpoint through each wire mode of the feature link, next to its bytes (no retraining).

    .venv/bin/python bench/wire_ap.py --data data/synth --split val [--checkpoint CK] [--limit N] \
        [--out runs/wire_ap] [--threads 1]

For each of fp32, fp16, int8-per-tensor, int8-per-channel the checkpoint runs on the split with the link
simulated (emiff_core/model/wire_sim.py, equal bit for bit to msg_codec's encode + decode), and is scored with
the DAIR-V2X protocol. Bytes per frame: "AB" is the tensor in the wire dtype plus its int8 scales (what the
paper counts); "frame" is msg_codec.encode_frame's whole feature frame (header with calibration included),
"frame+zstd" the same with the lossless zstd payload (level 3). zstd changes no value, so a "+zstd" row has
the AP of its mode. Writes OUT/wire_ap.json and OUT/wire_ap.md.
"""
from __future__ import annotations

import argparse
import json
import sys
import time
from pathlib import Path

import numpy as np
import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))

WIRES = ("fp32", "fp16", "int8-per-tensor", "int8-per-channel")


def frame_bytes(f_T: torch.Tensor, wire: str, zstd: bool) -> int:
    """Bytes of msg_codec's feature frame carrying f_T (1, c, h, w) in `wire`."""
    from msg_codec.feature_frame import FeatureFrame, encode_frame
    dtype, _, quant = wire.partition("-")
    frame = FeatureFrame(tensor=f_T.detach().cpu().numpy().astype(np.float32), K=np.eye(3), image_wh=(1920, 1080),
                         scale_wh=(1.0, 1.0), pad_hw=(f_T.shape[-2] * 4, f_T.shape[-1] * 4), T_world_cam=np.eye(4),
                         stamp_ns=0)
    return len(encode_frame(frame, dtype, quant or None, zstd=zstd))


def run_wire(checkpoint, pairs, wire: str, device) -> dict:
    from emiff_core.infer import load_model
    from emiff_core.validate import evaluate_model
    model = load_model(checkpoint, device, wire)
    sizes = {"frame": [], "frame+zstd": []}

    def hook(m, i, o) -> None:
        # the encoder sees the unquantised f_T; encode_frame quantises it as the wire does
        sizes["frame"].append(frame_bytes(o, wire, False))
        sizes["frame+zstd"].append(frame_bytes(o, wire, True))
    h = model.infra.register_forward_hook(hook)
    t0 = time.perf_counter()
    res = evaluate_model(model, pairs, device)
    h.remove()
    return {"wire": wire, "ap_3d_0.5": res["3d"]["0.5"], "ap_bev_0.5": res["bev"]["0.5"], "ab_bytes": res["ab_bytes"],
            "frame_bytes": float(np.mean(sizes["frame"])), "frame_zstd_bytes": float(np.mean(sizes["frame+zstd"])),
            "frames": res["frames"], "seconds": time.perf_counter() - t0}


def table(rows: list[dict]) -> str:
    lines = ["| wire | AP_3D@0.5 | AP_BEV@0.5 | BEV 0-30 | BEV 30-50 | BEV 50-100 | AB (tensor) B | frame B | frame+zstd B |",
             "|---|---:|---:|---:|---:|---:|---:|---:|---:|"]
    for r in rows:
        b = r["ap_bev_0.5"]
        lines.append(f"| {r['wire']} | {r['ap_3d_0.5']['overall']:.2f} | {b['overall']:.2f} | {b['0-30']:.2f} | "
                     f"{b['30-50']:.2f} | {b['50-100']:.2f} | {r['ab_bytes']:,.0f} | {r['frame_bytes']:,.0f} | "
                     f"{r['frame_zstd_bytes']:,.0f} |")
    return "\n".join(lines)


def main(argv=None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--checkpoint", default=None, help="default: the shipped lite checkpoint")
    p.add_argument("--limit", type=int, default=None)
    p.add_argument("--wires", nargs="+", choices=WIRES, default=list(WIRES))
    p.add_argument("--out", default="runs/wire_ap")
    p.add_argument("--threads", type=int, default=1)
    p.add_argument("--device", default="cpu")
    a = p.parse_args(argv)
    torch.set_num_threads(a.threads)
    from emiff_core.data import load_pairs
    pairs = load_pairs(a.data, split=a.split, limit=a.limit)
    out = Path(a.out)
    out.mkdir(parents=True, exist_ok=True)
    rows = []
    for wire in a.wires:
        rows.append(run_wire(a.checkpoint, pairs, wire, torch.device(a.device)))
        print(f"{wire}: AP_BEV@0.5 {rows[-1]['ap_bev_0.5']['overall']:.2f} in {rows[-1]['seconds']:.0f} s", file=sys.stderr)
        (out / "wire_ap.json").write_text(json.dumps(rows, indent=1))
        (out / "wire_ap.md").write_text(table(rows) + "\n")
    print(table(rows))
    return 0


if __name__ == "__main__":
    sys.exit(main())
