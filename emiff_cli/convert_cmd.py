"""`emiff convert DAIR_ROOT OUT.mcap`: the command line of replay/convert.py (options, checks, one run).

A bad folder, option or output path: one line on stderr and exit code 2; Ctrl-C: exit 130, nothing written.
"""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from replay.convert import TOPIC_TYPES, convert


def _parser() -> argparse.ArgumentParser:
    p = argparse.ArgumentParser(prog="emiff convert", description="DAIR-V2X-C folder -> MCAP of the replay topics")
    p.add_argument("root", help="DAIR-V2X-C folder (cooperative-vehicle-infrastructure/)")
    p.add_argument("out", help="output .mcap")
    p.add_argument("--split", default="all", help="train|val|test|test_A|all (default all)")
    p.add_argument("--split-file", default=None, help="cooperative split JSON (default: the official one)")
    p.add_argument("--limit", type=int, default=None, help="first N pairs only")
    p.add_argument("--async-k", type=int, default=0, help="VIC-Async-k: infrastructure frame k steps earlier")
    p.add_argument("--no-progress", action="store_true", help="no progress bar")
    return p


def main(argv: list[str] | None = None) -> int:
    a = _parser().parse_args(argv)
    from emiff_core.data import DatasetError
    from replay.mcap_io import McapIOError
    from replay.out_path import OutputPathError
    if a.limit is not None and a.limit < 1:
        print(f"emiff convert: --limit {a.limit}: expected a positive number of pairs", file=sys.stderr)
        return 2
    if a.async_k < 0:
        print(f"emiff convert: --async-k {a.async_k}: expected an integer >= 0", file=sys.stderr)
        return 2
    try:
        writer = convert(a.root, a.out, a.split, a.split_file, a.async_k, a.limit, progress=not a.no_progress)
    except (DatasetError, OutputPathError) as e:
        print(f"emiff convert: {e}", file=sys.stderr)
        return 2
    except McapIOError as e:
        print(f"emiff convert: {e}", file=sys.stderr)
        return 1
    except KeyboardInterrupt:
        print(f"emiff convert: interrupted, {a.out} not written", file=sys.stderr)
        return 130
    total_msgs, total_bytes = sum(writer.counts.values()), Path(a.out).stat().st_size
    for topic in TOPIC_TYPES:
        print(f"{topic:<42} {writer.counts[topic]:>7} msgs {writer.data_bytes[topic]:>14,} B")
    print(f"wrote {a.out}: {total_msgs} messages, {sum(writer.data_bytes.values()):,} B of CDR, "
          f"{total_bytes:,} B on disk")
    return 0
