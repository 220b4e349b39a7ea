"""`emiff link`: the infrastructure and vehicle nodes on two hosts (network namespaces) joined by a veth pair
with a tbf rate limit, DDS over UDP between them, bytes counted on the wire; teardown after success, Ctrl-C
and failure. These tests need root and iproute2 (CI runs as root): without them they FAIL with the reason
`emiff link` gives (one line), they are not skipped."""
from __future__ import annotations

import json
import os
import re
import signal
import subprocess
import sys
import time
from pathlib import Path

import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

pytestmark = pytest.mark.ros
N = 3
KEYS = ("rate", "frames", "fused", "vehicle_only", "feature_message_bytes", "wire_bytes_per_frame",
        "feature_latency_ms", "ap_bev_0.5", "left_behind")
FEATURE = "/infrastructure/emiff/feature"


def link_cmd(tiny_set, out: Path, *extra: str) -> list[str]:
    return [sys.executable, "-m", "emiff_cli", "link", "--data", str(tiny_set.root), "--split", "val",
            "--checkpoint", str(tiny_set.checkpoint), "--preset", "tiny", "--out", str(out), *extra]


def started(stderr: str) -> tuple[list[str], list[int]]:
    """The namespaces and the child pids that `emiff link` reported on stderr."""
    hosts = re.findall(r"hosts (\S+) \(\S+\) <-> (\S+) \(", stderr)
    return [h for pair in hosts for h in pair], [int(p) for p in re.findall(r"started \S+ \(pid (\d+)\)", stderr)]


def assert_nothing_left(namespaces: list[str], pids: list[int]) -> None:
    listed = subprocess.run(["ip", "netns", "list"], capture_output=True, text=True).stdout
    assert not [ns for ns in namespaces if ns in listed], listed
    links = subprocess.run(["ip", "-o", "link", "show"], capture_output=True, text=True).stdout
    assert "v2x0" not in links, links
    alive = [p for p in pids if Path(f"/proc/{p}").exists()
             and Path(f"/proc/{p}/stat").read_text().rsplit(")", 1)[1].split()[0] != "Z"]
    assert not alive, f"processes still running: {alive}"


def test_two_hosts_over_a_rate_limited_link(ros_domain, tiny_set, tmp_path):
    out = tmp_path / "link"
    # wait_ms 60 s: every frame waits for its own feature however slow the shared CPU is (fused == frames)
    res = subprocess.run(link_cmd(tiny_set, out, "--rate", "3mbit", "--frames", str(N), "--wait-ms", "60000",
                                  "--json"), env=ros_domain, capture_output=True, text=True, timeout=900)
    assert res.returncode == 0, res.stderr[-3000:]
    s = json.loads(res.stdout.strip().splitlines()[-1])
    assert all(k in s for k in KEYS), sorted(s)
    assert s["rate"] == "3mbit" and s["rate_bps"] == 3_000_000
    assert (s["frames"], s["fused"], s["vehicle_only"]) == (N, N, 0)
    assert s["left_behind"] == {"namespaces": [], "links": [], "processes": []}
    namespaces, pids = started(res.stderr)
    assert len(namespaces) == 2 and len(pids) == 7, res.stderr
    assert_nothing_left(namespaces, pids)
    # every feature crossed the veth: the infrastructure host's counter holds at least their serialized bytes
    assert s["features_sent"] == N and s["features_delivered"] == N
    assert s["infra_tx_bytes_whole_run"] >= N * s["feature_message_bytes"] > 0
    # only the feature (and the ROS graph's own discovery topic) carries user data from the infrastructure host
    crossing = {k.split(" ", 1)[1] for k, v in s["data_bytes_by_topic_whole_run"].items() if k.startswith("in ") and v}
    assert "rt" + FEATURE in crossing and crossing <= {"rt" + FEATURE, "ros_discovery_info"}, crossing
    assert s["data_bytes_by_topic_whole_run"]["in rt" + FEATURE] >= N * s["feature_message_bytes"]
    assert s["feature_latency_ms"]["p50"] > 0 and s["link_latency_ms"]["p50"] > 0
    # the recording reads back with an independent decoder: one detections message per vehicle frame
    with open(s["mcap"], "rb") as f:
        decoded = list(make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()]).iter_decoded_messages())
    topics = [ch.topic for _, ch, _, _ in decoded]
    assert topics.count("/vehicle/emiff/detections") == N and topics.count(FEATURE) == N
    assert not [t for t in topics if t.startswith("/infrastructure/camera")]
    results = sorted((out / "results").glob("*.json"))
    assert [r.stem for r in results] == [p.vehicle_id for p in tiny_set.pairs_of_split("val")[:N]]


def test_ctrl_c_tears_everything_down(ros_domain, tiny_set, tmp_path):
    proc = subprocess.Popen(link_cmd(tiny_set, tmp_path / "link", "--rate", "1mbit", "--frames", "5"),
                            env=ros_domain, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    err = ""
    try:
        deadline = time.monotonic() + 600
        while "started replay_vehicle" not in err and time.monotonic() < deadline and proc.poll() is None:
            err += proc.stderr.readline()
        assert "started replay_vehicle" in err, err[-3000:]
        proc.send_signal(signal.SIGINT)
        err += proc.communicate(timeout=120)[1]
    finally:
        if proc.poll() is None:
            proc.kill()
    assert proc.returncode == 130, err[-3000:]
    assert "interrupted" in err.strip().splitlines()[-1]
    namespaces, pids = started(err)
    assert len(namespaces) == 2 and len(pids) == 7, err
    assert_nothing_left(namespaces, pids)


def test_a_failing_node_tears_everything_down(ros_domain, tiny_set, tmp_path):
    res = subprocess.run(link_cmd(tiny_set, tmp_path / "link", "--frames", "2", "--max-age-ms", "-1"),
                         env=ros_domain, capture_output=True, text=True, timeout=600)
    assert res.returncode == 1, res.stderr[-3000:]
    assert "vehicle" in res.stderr.strip().splitlines()[-1]
    namespaces, pids = started(res.stderr)
    assert len(namespaces) == 2 and pids, res.stderr
    assert_nothing_left(namespaces, pids)


def test_without_iproute2_it_says_so_in_one_line(ros_domain, tiny_set, tmp_path):
    env = dict(ros_domain, PATH=str(tmp_path))      # no ip, no tc
    res = subprocess.run(link_cmd(tiny_set, tmp_path / "link"), env=env, capture_output=True, text=True, timeout=300)
    assert res.returncode == 2
    assert res.stderr.strip().splitlines() == ["emiff link: needs iproute2 (ip, tc not found on PATH): "
                                               "install iproute2 and run as root"]
    assert not (tmp_path / "link").exists()


def test_rate_and_wire_arguments():
    from emiff_cli.link import parse_wire
    from emiff_cli.link_net import LinkShape, parse_rate
    assert parse_rate("6mbit") == 6_000_000 and parse_rate("500kbit") == 500_000 and parse_rate("none") is None
    for bad in ("6 mbps", "-1mbit", "fast"):
        with pytest.raises(ValueError, match="--rate"):
            parse_rate(bad)
    assert parse_wire("int8-per-channel+zstd") == ("int8-per-channel", True) and parse_wire("fp16") == ("fp16", False)
    with pytest.raises(ValueError, match="--wire"):
        parse_wire("fp16+lz4")
    args = LinkShape(6_000_000, queue_ms=100).tbf_args()
    assert args == ["rate", "6000000bit", "burst", "7500", "limit", "75000"]
    assert LinkShape(1_000_000).tbf_args()[3:] == ["3028", "limit", str(16 * 1514)]   # floors: 2 and 16 packets


def _rtps_data_frame(stamp_ns: int, source_ns: int, sn: int, dport: int) -> bytes:
    """Ethernet + IPv4 + UDP + an RTPS message (INFO_TS, DATA of a user writer with a CDR header stamp)."""
    import struct
    sec, nsec = divmod(stamp_ns, 1_000_000_000)
    payload = b"\x00\x01\x00\x00" + struct.pack("<iI", sec, nsec) + b"payload!"
    ts_sec, ts_ns = divmod(source_ns, 1_000_000_000)
    info_ts = struct.pack("<BBH", 0x09, 0x01, 8) + struct.pack("<iI", ts_sec, (ts_ns << 32) // 1_000_000_000)
    body = struct.pack("<HH", 0, 16) + b"\x00\x00\x00\x00" + b"\x00\x00\x12\x03" + struct.pack("<iI", 0, sn) + payload
    data = struct.pack("<BBH", 0x15, 0x05, len(body)) + body          # flags: little endian, D (data)
    rtps = b"RTPS\x02\x03\x01\x0f" + bytes(range(12)) + info_ts + data
    udp = struct.pack("!HHHH", 40000, dport, 8 + len(rtps), 0) + rtps
    ip = struct.pack("!BBHHHBBH4s4s", 0x45, 0, 20 + len(udp), 7, 0, 64, 17, 0, bytes([10, 77, 0, 1]), bytes([10, 77, 0, 2]))
    return b"\x02" * 6 + b"\x04" * 6 + b"\x08\x00" + ip + udp


def test_capture_classes_samples_and_survives_truncated_packets():
    from emiff_cli.link_wire import Capture, ports
    cap = Capture(domain=29)
    user_port = ports(29)[1] + 1                     # a participant's user-traffic port (odd offset)
    frame = _rtps_data_frame(stamp_ns=1_700_000_000_123_456_789, source_ns=1_700_000_000_150_000_000, sn=5,
                             dport=user_port)
    cap.add(frame, outgoing=False, t_ns=1_700_000_000_160_000_000)
    cap.add(frame, outgoing=False, t_ns=1_700_000_000_170_000_000)   # the same sample again: a resend
    r = cap.report()
    assert {k: sum(v.values()) for k, v in r["bytes"].items()} == {"in/data": len(frame), "in/resent": len(frame)}
    (s,) = r["samples"]
    assert s["stamp_ns"] == 1_700_000_000_123_456_789 and s["complete_ns"] == 1_700_000_000_160_000_000
    assert abs(s["source_ns"] - 1_700_000_000_150_000_000) <= 1
    meta = _rtps_data_frame(1, 1, 1, dport=ports(29)[0])                 # to the SPDP port: discovery
    cap.add(meta, outgoing=True, t_ns=1)
    assert sum(cap.report()["bytes"]["out/discovery"].values()) == len(meta)
    for n in range(len(frame)):                      # bytes on the wire are untrusted: no cut may raise
        Capture(domain=29).add(frame[:n], outgoing=False, t_ns=0)


def test_replay_shift_stamps_needs_start_at():
    from replay.play_cli import _options, _parser
    with pytest.raises(ValueError, match="--shift-stamps needs --start-at"):
        _options(_parser().parse_args(["x.mcap", "--shift-stamps"]))
    opts = _options(_parser().parse_args(["x.mcap", "--start-at", "123", "--shift-stamps"]))
    assert (opts.start_at_ns, opts.shift_stamps) == (123, True)
