"""`emiff sample OUT --pairs N --seed S [--image-size WxH] [--full-size] [--frames-per-scene F] [--workers W]
[--release-quirks]`

Writes a synthetic DAIR-V2X-C-format folder (layout.py); with --release-quirks the files take the forms
measured on the released files, a non-rigid infrastructure camera included (quirks.py, docs/dataset.md). The folder is built as OUT.partial and renamed
to OUT only when complete, so a failure or Ctrl-C leaves no half data set behind. Same seed and
options -> byte-identical JSON and JPEG files, whatever the worker count.
"""
from __future__ import annotations

import argparse
import os
import shutil
import sys
from pathlib import Path

from replay.synthetic.layout import make_plan, write_dataset
from replay.synthetic.scene import FULL_SIZE

DEFAULT_SIZE = (960, 540)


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


def generate(out: Path, pairs: int, seed: int, size: tuple[int, int] = DEFAULT_SIZE, frames_per_scene: int = 15,
             workers: int = 1, progress=sys.stderr, release_quirks: bool = False) -> None:
    """Write the data set atomically: build OUT.partial, then rename it to OUT. Raises FileExistsError
    when OUT exists and is not empty; on any exception (Ctrl-C included) OUT.partial is removed."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not empty; choose a new folder or remove it")
    plan = make_plan(pairs, seed, size[0], size[1], frames_per_scene, release_quirks)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)            # left by a killed run
    try:
        write_dataset(partial, plan, workers=max(1, workers), progress=progress)
        if out.exists():
            out.rmdir()
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise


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
