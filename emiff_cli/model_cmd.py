"""`emiff model`: a preset's module table (shapes, parameters, MACs) and transmitted bytes, on the meta device
(emiff_core/model/summary.py)."""
from __future__ import annotations

import argparse
import json
import sys

from emiff_core.model.config import PRESETS, VARIANTS, parse_overrides, resolve
from emiff_core.model.summary import format_table, summarize


def _image(text: str) -> tuple[int, int]:
    try:
        w, h = (int(v) for v in text.lower().split("x"))
    except ValueError:
        raise argparse.ArgumentTypeError(f"--image {text!r}: expected WxH, e.g. 960x540") from None
    if w <= 0 or h <= 0:
        raise argparse.ArgumentTypeError(f"--image {text!r}: width and height must be positive")
    return w, h


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="emiff model", description=__doc__.splitlines()[0].strip("`"))
    p.add_argument("--preset", default="paper", choices=list(PRESETS))
    p.add_argument("--variant", default="emiff", choices=list(VARIANTS))
    p.add_argument("--image", type=_image, default=None, help="resize target WxH (default: the preset's)")
    p.add_argument("--set", dest="overrides", action="append", default=[], metavar="KEY=JSON",
                   help="override a ModelConfig field as `emiff train --set` does (e.g. --set scr=256)")
    p.add_argument("--json", action="store_true", help="also print one JSON object as the last line")
    args = p.parse_args(argv)
    try:
        over = parse_overrides(args.overrides)
        if args.image:
            over["image_size"] = args.image
        s = summarize(resolve(args.preset, args.variant, **over))
    except ValueError as e:
        print(f"emiff model: {e}", file=sys.stderr)
        return 2
    print(format_table(s))
    if args.json:
        print(json.dumps({k: v for k, v in s.items() if k != "modules"}))
    return 0

