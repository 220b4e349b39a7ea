"""Recordings survive kill -9 and corrupt files are refused, through the command line.

- `emiff record` killed with SIGKILL: its OUT.partial holds every message older than the flush bound;
  `emiff replay` publishes them and `emiff recover` writes a finalised copy (read back with mcap's own reader),
  both saying how many messages were recovered.
- `emiff eval --mcap` scores a demo-like recording whose writer was killed before the summary.
- A finalised file with a bad chunk CRC, a corrupt record length, or 8 bytes is one line naming the record
  and offset (exit 2), and nothing is published; tampered boxes are not scored.
"""
from __future__ import annotations

import os
import signal
import struct
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest

from replay import convert as conv
from tests.core.dair_fixture import write_dair_fixture

EMIFF = str(Path(sys.executable).with_name("emiff"))
POSE = "/vehicle/pose"
REPO = Path(__file__).resolve().parents[2]


def run(args: list[str], env=None, timeout: float = 300) -> subprocess.CompletedProcess:
    return subprocess.run([EMIFF, *args], env=env, capture_output=True, text=True, timeout=timeout)


def records(path: Path) -> list[tuple[int, int, int]]:
    """(offset, opcode, length) of each top-level record, parsed here by hand."""
    data = path.read_bytes()
    out, pos = [], 8
    while pos + 9 <= len(data):
        op, n = struct.unpack_from("<BQ", data, pos)
        out.append((pos, op, n))
        pos += 9 + n
        if op == 0x02:
            break
    return out


def count_messages(path: Path) -> int:
    from replay.mcap_read import Walk, walk
    w = Walk(path)
    try:
        for _ in walk(path, w):
            pass
    except ValueError:
        return 0
    return w.messages


@pytest.fixture(scope="module")
def dair(tmp_path_factory) -> tuple[Path, Path]:
    root = tmp_path_factory.mktemp("dair")
    write_dair_fixture(root)
    out = root.parent / "pairs.mcap"
    assert conv.main([str(root), str(out), "--no-progress"]) == 0
    return root, out


@pytest.mark.ros
def test_record_killed_with_sigkill_is_recovered(ros_domain, tmp_path):
    from mcap.reader import make_reader
    from tests.nodes.harness import Bus
    from msg_codec.camera import pose_msg
    out = tmp_path / "rec.mcap"
    partial = tmp_path / "rec.mcap.partial"
    log = open(tmp_path / "record.log", "wb")
    bus = Bus(ros_domain)
    rec = subprocess.Popen([EMIFF, "record", POSE, "-o", str(out), "--discover-timeout", "120"], env=ros_domain,
                           stdout=log, stderr=subprocess.STDOUT, start_new_session=True)
    n = 40
    try:
        deadline = time.monotonic() + 120
        while bus.pubs[POSE].get_subscription_count() == 0:
            assert time.monotonic() < deadline and rec.poll() is None, "the recorder never subscribed"
            time.sleep(0.05)
        time.sleep(1.0)   # the recorder's reader is matched both ways before the first message
        for i in range(n):
            bus.pubs[POSE].publish(pose_msg(np.eye(4), (i + 1) * 10**9))
        deadline = time.monotonic() + 60   # the flush bound (0.5 s) puts them on disk with no further message
        while count_messages(partial) < n:
            assert time.monotonic() < deadline, f"{count_messages(partial)} of {n} messages on disk after 60 s"
            time.sleep(0.1)
        os.kill(rec.pid, signal.SIGKILL)
        rec.wait(timeout=30)
    finally:
        if rec.poll() is None:
            rec.kill()
        bus.close()
        log.close()
    assert not out.exists() and partial.is_file()
    total = count_messages(partial)          # the poses, and whatever else the recorder writes with them (TF)
    replay = run(["replay", str(partial), "--wait-subscribers", "0", "--rate", "1000"], ros_domain)
    assert replay.returncode == 0, replay.stderr
    assert total >= n and f"recovered {total} messages" in replay.stderr, replay.stderr
    assert f"{POSE}" in replay.stdout and f" {n}" in replay.stdout.split(POSE)[1].splitlines()[0], replay.stdout
    fixed = tmp_path / "fixed.mcap"
    r = run(["recover", str(partial), str(fixed)])
    assert r.returncode == 0 and f"messages={total}" in r.stdout and f"recovered {total} messages" in r.stderr, r.stderr
    with open(fixed, "rb") as f:                         # mcap's own reader: a finalised file with a summary
        summary = make_reader(f).get_summary()
    assert summary.statistics.message_count == total
    assert summary.statistics.channel_message_counts[next(c.id for c in summary.channels.values() if c.topic == POSE)] == n


def write_killed_recording(dair, tmp_path: Path, compressed: bool = True) -> Path:
    """A demo-like recording (GT boxes as detections, the pairs metadata) whose writer is SIGKILLed."""
    root, pairs_mcap = dair
    script = f"""
import os, signal, sys
sys.path.insert(0, {str(REPO)!r})
from emiff_core.data import load_pairs
from msg_codec.markers import boxes_to_marker_array
from rclpy.serialization import serialize_message
from replay.convert import METADATA_PAIRS
from replay.mcap_io import McapWriter, read_metadata
import numpy as np
w = McapWriter({str(tmp_path / 'demo.mcap')!r}, flush_s=0.0)
w.add_metadata(METADATA_PAIRS, read_metadata({str(pairs_mcap)!r})[METADATA_PAIRS])
for p in load_pairs({str(root)!r}, split="all"):
    stamp = p.vehicle_stamp_us * 1000
    arr = boxes_to_marker_array(p.gt_boxes, np.linspace(0.9, 0.5, len(p.gt_boxes)), stamp)
    w.write("/vehicle/emiff/detections", "visualization_msgs/msg/MarkerArray", serialize_message(arr), stamp)
os.kill(os.getpid(), signal.SIGKILL)
"""
    r = subprocess.run([sys.executable, "-c", script], capture_output=True, text=True, timeout=120)
    assert r.returncode == -signal.SIGKILL, r.stderr
    return tmp_path / "demo.mcap.partial"


def test_eval_scores_a_recording_without_summary(dair, tmp_path):
    partial = write_killed_recording(dair, tmp_path)
    r = run(["eval", "--mcap", str(partial), "--data", str(dair[0]), "--split", "all", "--out", str(tmp_path / "res")])
    assert r.returncode == 0, r.stderr
    assert "recovered 3 messages" in r.stderr, r.stderr
    assert "3 recorded frames" in r.stdout, r.stdout
    fixed = tmp_path / "fixed.mcap"                       # the same table as the recovered, finalised copy's
    assert run(["recover", str(partial), str(fixed)]).returncode == 0
    r2 = run(["eval", "--mcap", str(fixed), "--data", str(dair[0]), "--split", "all", "--out", str(tmp_path / "r2")])
    assert r2.returncode == 0 and "recovered" not in r2.stderr, r2.stderr
    assert r.stdout.splitlines()[1:] == r2.stdout.splitlines()[1:]


def corrupt(src: Path, dst: Path, offset: int, data: bytes) -> Path:
    b = bytearray(src.read_bytes())
    b[offset:offset + len(data)] = data
    dst.write_bytes(bytes(b))
    return dst


@pytest.mark.ros
def test_corrupt_files_are_refused_before_anything_is_published(ros_domain, dair, tmp_path):
    _, good = dair
    chunks = [(o, n) for o, op, n in records(good) if op == 0x06]
    assert len(chunks) >= 1
    o, n = chunks[-1]
    middle = o + 9 + n // 2
    flipped = corrupt(good, tmp_path / "flipped.mcap", middle, bytes([good.read_bytes()[middle] ^ 0xFF]))
    length = corrupt(good, tmp_path / "length.mcap", o + 1, struct.pack("<Q", n + 10**9))
    tiny = tmp_path / "tiny.mcap"
    tiny.write_bytes(b"\x89MCAP0\r\n")
    for path, expect in ((flipped, f"Chunk record at offset {o}"), (length, f"CHUNK record at offset {o}"),
                         (tiny, "no complete message")):
        r = run(["replay", str(path), "--wait-subscribers", "0"], ros_domain)
        lines = [l for l in r.stderr.strip().splitlines() if not l.startswith("[INFO]")]
        assert r.returncode == 2 and len(lines) == 1, (path.name, r.stderr)
        assert str(path) in lines[0] and expect.lower() in lines[0].lower(), (path.name, lines[0])
        assert "replay summary" not in r.stdout and "Traceback" not in r.stderr, r.stdout


def test_tampered_boxes_are_not_scored(dair, tmp_path):
    partial = write_killed_recording(dair, tmp_path)
    fixed = tmp_path / "fixed.mcap"
    assert run(["recover", str(partial), str(fixed)]).returncode == 0
    chunks = [(o, n) for o, op, n in records(fixed) if op == 0x06]
    o, n = chunks[0]
    b = fixed.read_bytes()
    # decompress the chunk, change one byte of a box, recompress with the old CRC: only the CRC can tell
    import zstandard
    from mcap.records import Chunk
    from mcap.data_stream import ReadDataStream
    import io
    ch = Chunk.read(ReadDataStream(io.BytesIO(b[o + 9:o + 9 + n])))
    raw = bytearray(zstandard.ZstdDecompressor().decompress(ch.data, max_output_size=ch.uncompressed_size))
    raw[len(raw) // 2] ^= 0x01
    comp = zstandard.compress(bytes(raw))
    body = struct.pack("<QQQQ", ch.message_start_time, ch.message_end_time, ch.uncompressed_size, 0)[:24] + \
        struct.pack("<I", ch.uncompressed_crc) + struct.pack("<I", 4) + b"zstd" + struct.pack("<Q", len(comp)) + comp
    tampered = tmp_path / "tampered.mcap"
    tail = b[o + 9 + n:]
    tampered.write_bytes(b[:o] + struct.pack("<BQ", 0x06, len(body)) + body + tail)
    r = run(["eval", "--mcap", str(tampered), "--data", str(dair[0]), "--split", "all", "--out", str(tmp_path / "r")])
    assert r.returncode != 0 and "CRC32" in r.stderr and "Traceback" not in r.stderr, (r.returncode, r.stderr)
    assert "AP_BEV" not in r.stdout
