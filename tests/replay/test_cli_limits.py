"""Smaller limits through the command line: replay --start / --rate far out of range, train --batch-size 0 and
--epochs 0 (one line, exit 2), and `replay --restamp` keeping the messages of one frame on one stamp."""
from __future__ import annotations

import subprocess
import sys
import threading
from collections import defaultdict
from pathlib import Path

import pytest

from replay import convert as conv
from tests.core.dair_fixture import write_dair_fixture

EMIFF = str(Path(sys.executable).with_name("emiff"))


@pytest.fixture(scope="module")
def dair(tmp_path_factory):
    root = tmp_path_factory.mktemp("dair") / "d"
    write_dair_fixture(root)
    out = root.parent / "pairs.mcap"
    assert conv.main([str(root), str(out), "--no-progress"]) == 0
    return root, out


def one_line_exit_2(args: list[str], text: str, env=None) -> None:
    r = subprocess.run([EMIFF, *args], capture_output=True, text=True, timeout=300, env=env)
    lines = [l for l in r.stderr.strip().splitlines() if not l.startswith("[INFO]")]   # rclpy's own log lines
    assert r.returncode == 2 and len(lines) == 1 and text in lines[0], (args, r.returncode, r.stderr[-2000:])


def test_replay_start_and_rate_limits(dair, ros_domain):
    _, mcap = dair
    one_line_exit_2(["replay", str(mcap), "--start", "1e300"], "--start 1e+300")
    one_line_exit_2(["replay", str(mcap), "--rate", "1e-300", "--wait-subscribers", "0"], "--rate")
    one_line_exit_2(["replay", str(mcap), "--start", "100000", "--wait-subscribers", "0"], "past the end", ros_domain)


def test_train_batch_size_and_epochs_zero(dair, tmp_path):
    root, _ = dair
    for flag in ("--batch-size", "--epochs"):
        out = tmp_path / flag.strip("-")
        one_line_exit_2(["train", "--preset", "tiny", "--data", str(root), "--split", "all", "--out", str(out),
                         flag, "0"], f"{flag} 0")
        assert not out.exists() or not any(out.iterdir())


@pytest.mark.ros
def test_restamp_keeps_a_frame_on_one_stamp(dair, ros_domain):
    from replay.convert import TOPIC_TYPES
    from replay.mcap_io import message_stamp_ns, msg_class
    from msg_codec.qos import REPLAY_PUB
    from tests.nodes.harness import Bus
    _, mcap = dair
    bus = Bus(ros_domain)
    got: dict[str, list[int]] = defaultdict(list)
    lock = threading.Lock()

    def on(topic):
        def cb(msg):
            with lock:
                got[topic].append(message_stamp_ns(msg))
        return cb
    subs = [bus.node.create_subscription(msg_class(ty), t, on(t), REPLAY_PUB) for t, ty in TOPIC_TYPES.items()]
    try:
        r = subprocess.run([EMIFF, "replay", str(mcap), "--restamp", "--rate", "20", "--wait-subscribers", "60"],
                           env=ros_domain, capture_output=True, text=True, timeout=300)
        assert r.returncode == 0, r.stderr
        assert bus.wait_for(lambda: all(len(got[t]) == 3 for t in TOPIC_TYPES), 60), dict(got)
    finally:
        del subs
        bus.close()
    for side in ("/vehicle/", "/infrastructure/"):
        topics = [t for t in TOPIC_TYPES if t.startswith(side)]
        for k in range(3):   # each pair's messages of one side: one stamp, and a new one per pair
            assert len({got[t][k] for t in topics}) == 1, (side, k, {t: got[t][k] for t in topics})
        assert len({got[topics[0]][k] for k in range(3)}) == 3
    gt = got["/ground_truth/boxes"]
    assert gt == got["/vehicle/camera/image/compressed"]
