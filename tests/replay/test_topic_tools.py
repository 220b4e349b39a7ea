"""`emiff topic` against a probe publisher in another process (real DDS, own domain per test)."""
from __future__ import annotations

import json
import math
import re
import subprocess
import sys
import time
from contextlib import contextmanager
from pathlib import Path

import numpy as np
import pytest

HERE = Path(__file__).resolve().parent
sys.path.insert(0, str(HERE))
import probe  # noqa: E402

EMIFF = str(Path(sys.executable).with_name("emiff"))
@contextmanager
def publisher(env, tmp_path, rate_hz=20.0):
    out = tmp_path / "pub.json"
    proc = subprocess.Popen([sys.executable, str(HERE / "probe.py"), "pub", "--out", str(out), "--rate", str(rate_hz),
                             "--timeout", "60"], env=env)
    try:
        deadline = time.monotonic() + 30
        while not out.exists() and time.monotonic() < deadline:
            time.sleep(0.05)
        assert out.exists(), "probe publisher did not start"
        yield json.loads(out.read_text())
    finally:
        proc.terminate()
        proc.wait(timeout=10)


def run_topic(env, *args, timeout=60) -> str:
    res = subprocess.run([EMIFF, "topic", *args], env=env, capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr
    return res.stdout


def summary(out: str, kind: str) -> dict[str, str]:
    line = next(l for l in out.splitlines() if l.startswith(f"{kind} summary:"))
    return dict(kv.split("=", 1) for kv in line.split(":", 1)[1].split())


def test_bw_reports_exact_serialized_bytes(ros_domain, tmp_path):
    with publisher(ros_domain, tmp_path) as expected:
        out = run_topic(ros_domain, "bw", "/probe/image", "--each", "--count", "12")
    sizes = expected["sizes"]  # len(serialize_message(msg)) for one cycle of the probe's messages
    got = [int(m) for m in re.findall(r"^msg \d+: (\d+) B$", out, re.M)]
    assert len(got) == 12
    # the tool joins mid-stream: what it saw must be a contiguous run of the cycle, byte-exact
    starts = [k for k in range(len(sizes)) if all(got[j] == sizes[(k + j) % len(sizes)] for j in range(len(got)))]
    assert starts, (got, sizes)
    s = summary(out, "bw")
    assert int(s["messages"]) == 12 and int(s["total_B"]) == sum(got)
    assert int(s["min_B"]) == min(got) and int(s["max_B"]) == max(got)
    assert math.isclose(float(s["mean_B"]), sum(got) / len(got), abs_tol=0.06)


def test_echo_prints_the_published_boxes(ros_domain, tmp_path):
    with publisher(ros_domain, tmp_path):
        out = run_topic(ros_domain, "echo", "/probe/boxes", "--count", "2")
    assert summary(out, "echo")["messages"] == "2"
    assert "stamp 42000000123 ns, frame vehicle_lidar, 3 boxes" in out
    rows = [l.split() for l in out.splitlines() if re.match(r"^\s+\d+\s+-?\d", l)]
    assert len(rows) == 2 * len(probe.PUB_BOXES)
    for rank, row in enumerate(rows[:3]):
        assert int(row[0]) == rank
        x, y, z, l, w, h, yaw = probe.PUB_BOXES[rank]
        np.testing.assert_allclose([float(v) for v in row[1:7]], [x, y, z, l, w, h], atol=6e-4)
        assert float(row[7]) == pytest.approx(math.degrees(yaw), abs=0.006)
        assert float(row[8]) == pytest.approx(probe.PUB_SCORES[rank], abs=6e-5)


def test_echo_other_types_are_a_short_summary(ros_domain, tmp_path):
    with publisher(ros_domain, tmp_path):
        out = run_topic(ros_domain, "echo", "/probe/image", "--count", "6")
    # the 1 MB message is shown as its length, never as data
    assert len(out) < 6000
    assert re.search(r"data: <\d+ items>", out) and "format: 'jpeg'" in out and "stamp: 10000000" in out


def test_hz_sees_about_the_published_rate_and_list_shows_types(ros_domain, tmp_path):
    with publisher(ros_domain, tmp_path, rate_hz=20.0):
        listed = run_topic(ros_domain, "list", "--wait", "4")
        out = run_topic(ros_domain, "hz", "/probe/boxes", "--count", "15")
    assert "/probe/image [sensor_msgs/msg/CompressedImage]" in listed
    assert "/probe/boxes [visualization_msgs/msg/MarkerArray]" in listed
    s = summary(out, "hz")
    assert int(s["messages"]) == 15 and int(s["window"]) == 14
    assert 20.0 * 0.3 < float(s["rate_hz"]) < 20.0 * 3  # loose: not a timing test
    assert float(s["min_s"]) <= float(s["max_s"])


def test_unknown_topic_is_one_clear_error(ros_domain):
    res = subprocess.run([EMIFF, "topic", "hz", "/nobody/here", "--discover-timeout", "0.5"], env=ros_domain,
                         capture_output=True, text=True, timeout=60)
    assert res.returncode == 2
    assert "/nobody/here" in res.stderr and "no publisher" in res.stderr
    assert len(res.stderr.strip().splitlines()) == 1


def test_message_type_names_are_validated():
    from replay.mcap_io import McapIOError, msg_class
    assert msg_class("sensor_msgs/msg/CompressedImage").__name__ == "CompressedImage"
    for bad in ("os/msg/System", "sensor_msgs/msg/Nope", "../x/msg/Y", "sensor_msgs.msg.Image", "sensor_msgs/srv/X"):
        with pytest.raises(McapIOError, match="message type"):
            msg_class(bad)
