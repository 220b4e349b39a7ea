"""Convert throughput: synthetic DAIR-V2X-C folders -> MCAP, pairs/s and MB/s.

    .venv/bin/python bench/bench_convert.py [--pairs 100] [--full-pairs 20] [--keep DIR]

Generates (once, cached under --keep) a default-size folder (960x540) and a full-size one (1920x1080)
with `emiff sample`, then times `replay.convert.convert` on each (wall and CPU seconds). Generation
time is not part of the numbers.
"""
from __future__ import annotations

import argparse
import resource
import subprocess
import sys
import tempfile
import time
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from msg_codec.topics import VEHICLE_IMAGE  # noqa: E402
from replay.convert import convert  # noqa: E402

EMIFF = str(Path(sys.executable).with_name("emiff"))


def _cpu_s() -> float:
    r = resource.getrusage(resource.RUSAGE_SELF)
    return r.ru_utime + r.ru_stime


def _sample(root: Path, pairs: int, full: bool) -> Path:
    if not (root / "cooperative" / "data_info.json").exists():
        cmd = [EMIFF, "sample", str(root), "--pairs", str(pairs), "--seed", "0"] + (["--full-size"] if full else [])
        t = time.monotonic()
        subprocess.run(cmd, check=True, capture_output=True)
        print(f"  generated {pairs} pairs in {time.monotonic() - t:.1f} s ({root})", flush=True)
    return root


def _bench(label: str, root: Path, out: Path) -> None:
    t, c = time.monotonic(), _cpu_s()
    writer = convert(root, out, progress=False)
    wall, cpu = time.monotonic() - t, _cpu_s() - c
    n = writer.counts[VEHICLE_IMAGE]
    cdr = sum(writer.data_bytes.values())
    print(f"{label}: {n} pairs in {wall:.2f} s wall / {cpu:.2f} s CPU = {n / wall:.1f} pairs/s, "
          f"{cdr / wall / 1e6:.1f} MB/s of CDR; file {out.stat().st_size / 1e6:.1f} MB "
          f"({cdr / n / 1e3:.0f} KB CDR per pair)", flush=True)


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", type=int, default=100, help="default-size pairs (960x540)")
    p.add_argument("--full-pairs", type=int, default=20, help="full-size pairs (1920x1080)")
    p.add_argument("--keep", default=None, help="cache folder for the generated data (default: a temp dir)")
    a = p.parse_args()
    base = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bench_convert_"))
    base.mkdir(parents=True, exist_ok=True)
    for label, pairs, full in (("default 960x540", a.pairs, False), ("full 1920x1080", a.full_pairs, True)):
        root = _sample(base / f"{'full' if full else 'default'}_{pairs}", pairs, full)
        _bench(label, root, base / f"{root.name}.mcap")
    return 0


if __name__ == "__main__":
    sys.exit(main())
