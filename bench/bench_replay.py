"""Replay of 1920x1080 pairs at 10 Hz to a subscriber process: delivered/lost per topic, latency p50/p95.

    .venv/bin/python bench/bench_replay.py [--pairs 3] [--seconds 30] [--keep DIR]

A few full-size synthetic pairs (`emiff sample --full-size`, vehicle frames 10 Hz apart) are converted and
played with `emiff replay --loop --restamp --limit 10*SECONDS` (header.stamp = publish wall time), while
tests/replay/probe.py subscribes (RELIABLE) to every topic in another process. Latency = receive wall time -
stamp. Both processes run with the project's SHM profile, in their own ROS_DOMAIN_ID.
"""
from __future__ import annotations

import argparse
import json
import os
import re
import resource
import signal
import subprocess
import sys
import tempfile
import time
from collections import defaultdict
from pathlib import Path

REPO = Path(__file__).resolve().parents[1]
sys.path.insert(0, str(REPO))

from ros_runtime.ros_env import ros_env  # noqa: E402
from replay.convert import convert  # noqa: E402
from replay.mcap_io import read_summary  # noqa: E402

EMIFF = str(Path(sys.executable).with_name("emiff"))
PROBE = REPO / "tests" / "replay" / "probe.py"


def _percentile(values: list[float], q: float) -> float:
    s = sorted(values)
    return s[min(len(s) - 1, int(round(q / 100 * (len(s) - 1))))] if s else float("nan")


def _prepare(base: Path, pairs: int) -> Path:
    root = base / f"full_{pairs}"
    if not (root / "cooperative" / "data_info.json").exists():
        subprocess.run([EMIFF, "sample", str(root), "--pairs", str(pairs), "--seed", "1", "--full-size"],
                       check=True, capture_output=True)
    out = base / f"full_{pairs}.mcap"
    if not out.exists():
        convert(root, out, progress=False)
    return out


def _run(mcap: Path, seconds: float, env: dict, work: Path) -> tuple[dict, list[dict], str]:
    topics = [f"{c.topic}={c.type_name}" for c in read_summary(mcap).channels]
    rec = work / "probe.jsonl"
    probe = subprocess.Popen([sys.executable, str(PROBE), "sub", "--out", str(rec), "--topics", *topics,
                              "--timeout", str(seconds + 120)], env=env)
    while not Path(str(rec) + ".ready").exists():
        time.sleep(0.05)
    frames = int(round(10 * seconds))
    res = subprocess.run([EMIFF, "replay", str(mcap), "--loop", "--restamp", "--limit", str(frames),
                          "--wait-subscribers", "15"], env=env, capture_output=True, text=True)
    if res.returncode != 0:
        raise SystemExit(f"replay failed: {res.stderr[-2000:]}")
    time.sleep(2.0)  # let the last samples land
    probe.send_signal(signal.SIGINT)
    probe.wait(timeout=30)
    published = {m.group(1): int(m.group(2)) for m in re.finditer(r"^\s+(/\S+)\s+(\d+)$", res.stdout, re.M)}
    received = [json.loads(l) for l in rec.read_text().splitlines()]
    summary = next(l for l in res.stdout.splitlines() if l.startswith("replay summary:"))
    return published, received, summary


def main() -> int:
    p = argparse.ArgumentParser(description=__doc__.split("\n")[0])
    p.add_argument("--pairs", type=int, default=3, help="full-size pairs to loop over")
    p.add_argument("--seconds", type=float, default=30.0)
    p.add_argument("--keep", default=None, help="cache folder for data (default: a temp dir)")
    a = p.parse_args()
    base = Path(a.keep) if a.keep else Path(tempfile.mkdtemp(prefix="bench_replay_"))
    base.mkdir(parents=True, exist_ok=True)
    mcap = _prepare(base, a.pairs)
    work = Path(tempfile.mkdtemp(prefix="bench_replay_run_"))
    env = ros_env(domain_id=os.getpid() % 101 + 1, log_dir=work)
    env["PYTHONPATH"] = str(REPO)
    t = time.monotonic()
    published, received, summary = _run(mcap, a.seconds, env, work)
    wall = time.monotonic() - t
    cpu = resource.getrusage(resource.RUSAGE_CHILDREN)
    by_topic = defaultdict(list)
    for r in received:
        by_topic[r["topic"]].append(r)
    print(f"{summary}\n{'topic':<42} {'published':>9} {'delivered':>9} {'lost':>5} {'p50_ms':>7} {'p95_ms':>7} "
          f"{'max_ms':>7} {'size_KB':>8}")
    for topic, n in sorted(published.items()):
        rs = by_topic[topic]
        lat = [(r["recv_ns"] - r["stamp_ns"]) / 1e6 for r in rs if r["stamp_ns"] is not None]
        size = sum(r["size"] for r in rs) / max(len(rs), 1) / 1e3
        print(f"{topic:<42} {n:>9} {len(rs):>9} {n - len(rs):>5} {_percentile(lat, 50):7.2f} "
              f"{_percentile(lat, 95):7.2f} {max(lat, default=float('nan')):7.2f} {size:8.1f}")
    print(f"wall {wall:.1f} s (incl. start-up); CPU of replay + subscriber {cpu.ru_utime + cpu.ru_stime:.1f} s")
    return 0


if __name__ == "__main__":
    sys.exit(main())
