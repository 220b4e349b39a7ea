"""`emiff checkpoint export|show`: strip a training checkpoint for shipping, or print a checkpoint's config and
extra (emiff_core/checkpoint.py)."""
from __future__ import annotations

import argparse
import json
import sys

from emiff_core.checkpoint import CheckpointError, export_checkpoint, load_checkpoint


def main(argv: list[str] | None = None) -> int:
    """emiff checkpoint export SRC DST [--fp32]  |  emiff checkpoint show PATH"""
    p = argparse.ArgumentParser(prog="emiff checkpoint")
    sub = p.add_subparsers(dest="cmd", required=True)
    e = sub.add_parser("export", help="strip a training checkpoint for shipping (fp16 storage unless --fp32)")
    e.add_argument("src")
    e.add_argument("dst")
    e.add_argument("--fp32", action="store_true")
    s = sub.add_parser("show", help="print a checkpoint's config and extra (no tensors)")
    s.add_argument("path")
    a = p.parse_args(argv)
    try:
        if a.cmd == "export":
            out = export_checkpoint(a.src, a.dst, half=not a.fp32)
            print(f"{out} ({out.stat().st_size / 2**20:.1f} MiB)")
        else:
            cfg, state, extra = load_checkpoint(a.path)
            info = {"config": cfg.to_dict(), "tensors": len(state),
                    "params": int(sum(v.numel() for v in state.values() if v.is_floating_point())),
                    "extra": {k: v for k, v in extra.items() if k not in ("optimizer", "scheduler")}}
            print(json.dumps(info, indent=2, default=str))
    except CheckpointError as err:
        print(f"emiff checkpoint: {err}", file=sys.stderr)
        return 2
    return 0

