"""How far the DCNs of a checkpoint sample from where a plain conv would: per DCN, the mean and max |offset|
in pixels of its input feature map, and that map's size, over a few val pairs (eval mode, no grad).

    .venv/bin/python bench/dcn_offsets.py --checkpoint runs/x/last.pt --data data/synth [--pairs 3]

Why it exists: trained from scratch at lr 1e-3 with the offset convs at the full learning rate, the vehicle
side's DCNs (their input is the FPN output, |x| ~ 10, unnormalised) moved their offsets by 13 px on average
after one epoch and by 37-86 px after eight, on feature maps of 80x48 down to 10x6: every tap then reads
zeros outside the map and the vehicle's multi-scale branch is dead. The infrastructure side's DCNs (their
input is BatchNorm+ReLU, |x| ~ 0.3) stayed under 1 px. `emiff train --dcn-offset-lr-mult 0.1` (the lite
recipe) keeps them in the map. A healthy DCN has offsets of a pixel or two, well inside its map.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

import torch

sys.path.insert(0, str(Path(__file__).resolve().parents[1]))  # run from anywhere in the repository

from emiff_core.model.dcn import offset_magnitudes  # noqa: E402


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--checkpoint", required=True)
    p.add_argument("--data", required=True)
    p.add_argument("--split", default="val")
    p.add_argument("--pairs", type=int, default=3)
    a = p.parse_args(argv)
    from emiff_core.data import load_pairs
    from emiff_core.data.pipeline import PairDataset, make_collate
    from emiff_core.infer import load_model, predict_batch
    model = load_model(a.checkpoint, torch.device("cpu"))
    ds = PairDataset(load_pairs(a.data, split=a.split, limit=a.pairs), model.cfg, train=False)
    collate = make_collate(model.cfg.pad_divisor)
    stats = offset_magnitudes(model, lambda: [predict_batch(model, collate([ds[i]])) for i in range(len(ds))])
    print(f"{'DCN':40s} {'mean |offset| px':>17s} {'max':>8s}  input map (h x w)")
    for name, (mean, mx, (h, w)) in stats.items():
        print(f"{name:40s} {mean:17.2f} {mx:8.1f}  {h} x {w}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
