"""Throughput of `emiff sample`: pairs/s (wall and CPU) at the default size and at 1920x1080.

Usage: .venv/bin/python bench/bench_sample.py [--pairs 50] [--full-pairs 4] [--workers 2]
Prints one line per setting; writes into a temporary folder that is removed afterwards.
"""
from __future__ import annotations

import argparse
import resource
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
if str(REPO) not in sys.path:
    sys.path.insert(0, str(REPO))

from replay.synthetic.dataset import DEFAULT_SIZE, generate  # noqa: E402
from replay.synthetic.scene import FULL_SIZE  # noqa: E402


def _cpu_s() -> float:
    """CPU seconds of this process and its finished children (the worker pool)."""
    own, kids = resource.getrusage(resource.RUSAGE_SELF), resource.getrusage(resource.RUSAGE_CHILDREN)
    return own.ru_utime + own.ru_stime + kids.ru_utime + kids.ru_stime


def run(pairs: int, size: tuple[int, int], workers: int, frames: int) -> None:
    with tempfile.TemporaryDirectory() as tmp:
        out = Path(tmp) / "dair"
        t0, c0 = time.perf_counter(), _cpu_s()
        generate(out, pairs, 0, size, frames, workers=workers, progress=None)
        wall, cpu = time.perf_counter() - t0, _cpu_s() - c0
        mb = sum(p.stat().st_size for p in out.rglob("*") if p.is_file()) / 1e6
    print(f"{pairs:4d} pairs {size[0]}x{size[1]} workers={workers}: {pairs / wall:6.2f} pairs/s wall "
          f"({wall:6.1f} s), {cpu / pairs:5.2f} CPU s/pair, {mb / pairs:5.2f} MB/pair")


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    p.add_argument("--pairs", type=int, default=50)
    p.add_argument("--full-pairs", type=int, default=4)
    p.add_argument("--workers", type=int, default=2)
    a = p.parse_args()
    run(a.pairs, DEFAULT_SIZE, a.workers, 10)
    run(a.full_pairs, FULL_SIZE, 1, a.full_pairs)
    return 0


if __name__ == "__main__":
    sys.exit(main())
