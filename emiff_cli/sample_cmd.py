"""`emiff sample OUT --pairs N --seed S [--image-size WxH] [--full-size] [--frames-per-scene F] [--workers W]
[--release-quirks]`: the command line of replay/synthetic/dataset.py (`generate`).

A bad option or a folder that is not empty: one line on stderr and exit code 2; Ctrl-C: exit 130, the partial
folder removed.
"""
from __future__ import annotations

import argparse
import os
import sys
from pathlib import Path

from replay.synthetic.dataset import DEFAULT_SIZE, generate
from replay.synthetic.scene import FULL_SIZE


def _size(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"image size {text!r}: expected WxH, e.g. 960x540") from None
    if not (64 <= w <= 4096 and 64 <= h <= 4096):
        raise argparse.ArgumentTypeError(f"image size {text!r}: each side must be in 64..4096 pixels")
    return w, h


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff sample", description="write a synthetic DAIR-V2X-C-format folder")
    p.add_argument("out", type=Path, help="output folder (must not exist or be empty)")
    p.add_argument("--pairs", type=int, default=300, help="cooperative pairs to write (default 300)")
    p.add_argument("--seed", type=int, default=0, help="random seed (default 0)")
    p.add_argument("--image-size", type=_size, default=DEFAULT_SIZE, metavar="WxH",
                   help=f"image size of both cameras (default {DEFAULT_SIZE[0]}x{DEFAULT_SIZE[1]}; K scales with it)")
    p.add_argument("--full-size", action="store_true", help=f"{FULL_SIZE[0]}x{FULL_SIZE[1]}, as released")
    p.add_argument("--frames-per-scene", type=int, default=15, help="vehicle frames per batch at 10 Hz (default 15)")
    p.add_argument("--workers", type=int, default=min(os.cpu_count() or 1, 2),
                   help="worker processes, one scene each (default: up to 2); the output does not depend on it")
    p.add_argument("--release-quirks", action="store_true",
                   help="write the released files' forms: non-rigid infrastructure camera (det 0.81), CameraInfo "
                        "dumps, both batch-key forms, a vehicle frame in two pairs, ... (docs/dataset.md)")
    return p


def main(argv: list[str] | None = None) -> int:
    args = _parser().parse_args(argv)
    size = FULL_SIZE if args.full_size else args.image_size
    try:
        generate(args.out, args.pairs, args.seed, size, args.frames_per_scene, args.workers,
                 release_quirks=args.release_quirks)
    except (FileExistsError, ValueError) as e:
        print(f"emiff sample: {e}", file=sys.stderr)
        return 2
    except KeyboardInterrupt:
        print(f"emiff sample: interrupted; removed {args.out}.partial", file=sys.stderr)
        return 130
    print(f"emiff sample: wrote {args.pairs} pairs to {args.out}", file=sys.stderr)
    return 0
