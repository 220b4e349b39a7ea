"""`emiff train` / `python -m emiff_cli.train`: the command line of emiff_core/train.py (options, checks, one run).

    emiff train --preset lite --data DAIR_ROOT --out runs/lite
    python -m torch.distributed.run --nproc_per_node 4 -m emiff_cli.train --preset paper --data DAIR_ROOT

Bad options: one line on stderr and exit code 2; a bad data folder, override or checkpoint: one line, exit 1.
"""
from __future__ import annotations

import argparse
import sys

import torch

from emiff_core import train
from emiff_core.device import DEVICE_CHOICES
from emiff_core.model.config import PRESETS, VARIANTS
from emiff_core.train import DEFAULT_EPOCHS, apply_recipe_defaults


def build_parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff train", description="train EMIFF on a DAIR-V2X-C folder (docs/model.md#input-and-schedule schedule)")
    p.add_argument("--preset", choices=list(PRESETS), default="lite")
    p.add_argument("--variant", choices=list(VARIANTS), default="emiff")
    p.add_argument("--data", required=True, help="DAIR-V2X-C root (cooperative-vehicle-infrastructure/)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=JSON",
                   help="override a ModelConfig field, value in JSON (e.g. --set infra_dropout=0 "
                        "--set 'image_size=[240,135]'); unknown keys are rejected")
    p.add_argument("--split", default="train")
    p.add_argument("--split-file", default=None, help="cooperative-split-data.json (default: the reader's choice)")
    p.add_argument("--limit", type=int, default=None, help="use only the first N pairs of the split")
    p.add_argument("--out", default="runs/train")
    p.add_argument("--resume", action="store_true", help="continue from OUT/last.pt")
    p.add_argument("--epochs", type=int, default=DEFAULT_EPOCHS)
    p.add_argument("--repeat", type=int, default=3, help="passes over the split per epoch (RepeatDataset)")
    p.add_argument("--batch-size", type=int, default=None,
                   help="per process (default: 2 for the paper presets, as the official vimi_960x540_12e_bs2 run; else 1)")
    p.add_argument("--lr", type=float, default=1e-4)
    p.add_argument("--weight-decay", type=float, default=1e-4)
    p.add_argument("--backbone-lr-mult", type=float, default=0.1)
    p.add_argument("--dcn-offset-lr-mult", type=float, default=1.0,
                   help="lr multiplier of the DCN offset convs (1 as the official config; the lite recipe uses 0.1: "
                        "from scratch, the vehicle side's offsets otherwise run off the feature map)")
    p.add_argument("--clip", type=float, default=35.0, help="max L2 norm of the gradient")
    p.add_argument("--workers", type=int, default=0, help="DataLoader worker processes")
    p.add_argument("--device", choices=DEVICE_CHOICES, default="auto")
    p.add_argument("--threads", type=int, default=None, help="CPU threads for torch (default: torch's choice)")
    p.add_argument("--amp", action=argparse.BooleanOptionalAction, default=False,
                   help="CUDA mixed precision (bf16, else fp16 + GradScaler); off by default: fp32 as the official run")
    p.add_argument("--backbone-weights", default=None, metavar="FILE",
                   help="torchvision-format ResNet state dict (e.g. ImageNet resnet50 .pth) loaded into every backbone "
                        "(weights_only; the paper fine-tunes ImageNet weights)")
    p.add_argument("--init-from", default=None, metavar="CK",
                   help="warm start: copy every tensor of this EMIFF checkpoint whose name and shape match (the rest "
                        "keeps its init), e.g. a compression point from the trained model with its own FC")
    p.add_argument("--val-every", type=int, default=None,
                   help="validate every N epochs and keep OUT/best.pt by val car AP_3D@0.5 (the official save_best); "
                        "0 = never (default: 1 for the paper presets, else 0)")
    p.add_argument("--val-split", default="val", help="split scored by --val-every (default val)")
    p.add_argument("--val-limit", type=int, default=None, help="score only the first N pairs of the val split")
    p.add_argument("--seed", type=int, default=0)
    p.add_argument("--max-steps", type=int, default=None, help="stop after this global step (saves OUT/last.pt)")
    p.add_argument("--wire", default=None, help="simulate the link in training: fp32, fp16, int8 ... (model2d)")
    p.add_argument("--log-every", type=int, default=10, help="progress line every N steps when stderr is no tty")
    return p


def main(argv: list[str] | None = None) -> int:
    args = build_parser().parse_args(argv)
    from emiff_core.errors import EmiffCoreError
    from emiff_core.data.errors import DatasetError
    try:
        apply_recipe_defaults(args)      # --batch-size / --val-every left unset: the preset's recipe
    except ValueError as e:
        print(f"emiff train: {e}", file=sys.stderr)
        return 2
    for name, value in (("--epochs", args.epochs), ("--batch-size", args.batch_size), ("--repeat", args.repeat)):
        if value is not None and value < 1:   # 0 epochs would exit 0 with nothing written; batch size 0 a
            # DataLoader traceback (None: the preset's default)
            print(f"emiff train: {name} {value}: expected an integer >= 1", file=sys.stderr)
            return 2
    threads = torch.get_num_threads()
    try:
        try:    # bad flags, config overrides, data folder or checkpoint to resume: one line
            r, n_pairs, start = train.prepare(args)
        except (ValueError, OSError, DatasetError) as e:
            print(f"emiff train: {e}", file=sys.stderr)
            return 1
        try:    # a bad file met during the run; anything else is a bug and keeps its traceback
            return train.run(r, n_pairs, start)
        except (EmiffCoreError, OSError) as e:       # DatasetError, ImageError, CheckpointError, ...
            print(f"emiff train: {e}", file=sys.stderr)
            return 1
    finally:
        torch.set_num_threads(threads)  # main() is also called in-process (tests): leave the caller's setting


if __name__ == "__main__":   # python -m torch.distributed.run --nproc_per_node N -m emiff_cli.train ...
    sys.exit(main())
