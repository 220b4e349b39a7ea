"""`emiff replay` and `emiff record` in their own processes, a probe subscriber in another (real DDS, own domain).

Every message of every topic must arrive, in order, byte-identical to the MCAP (the player publishes the
file's raw CDR; the probe strips the RTPS alignment padding of small samples before hashing).
"""
from __future__ import annotations

import hashlib
import json
import queue
import signal
import subprocess
import sys
import threading
import time
from collections import defaultdict
from pathlib import Path

import pytest

from replay import convert as conv
from replay.mcap_io import iter_raw, read_summary
from tests.core.dair_fixture import write_dair_fixture

HERE = Path(__file__).resolve().parent
EMIFF = str(Path(sys.executable).with_name("emiff"))
@pytest.fixture(scope="module")
def small_mcap(tmp_path_factory) -> Path:
    """3 pairs of tiny images (tests/core/dair_fixture.py), converted."""
    root = tmp_path_factory.mktemp("dair") / "dair"
    write_dair_fixture(root)
    out = root.parent / "pairs.mcap"      # never inside the dataset (emiff convert refuses that)
    assert conv.main([str(root), str(out), "--no-progress"]) == 0
    return out


@pytest.fixture(scope="module")
def full_size_mcap(tmp_path_factory) -> Path:
    """1 synthetic 1920x1080 pair (`emiff sample --full-size`), converted."""
    root = tmp_path_factory.mktemp("full")
    subprocess.run([EMIFF, "sample", str(root / "dair"), "--pairs", "1", "--seed", "3", "--full-size"],
                   check=True, capture_output=True, timeout=300)
    out = root / "full.mcap"
    assert conv.main([str(root / "dair"), str(out), "--no-progress"]) == 0
    return out


def expected_by_topic(path: Path) -> dict[str, list[tuple[int, str]]]:
    """What a replay publishes: every topic but TF (tf2_msgs is not on PyPI; tests/nodes/test_deploy.py)."""
    out = defaultdict(list)
    for m in iter_raw(path):
        if m.type_name != conv.TF_TYPE:
            out[m.topic].append((m.log_time_ns, hashlib.sha256(m.data).hexdigest()))
    return out


class Probe:
    """tests/replay/probe.py MODE in a subprocess; `records()` are its JSON lines."""

    def __init__(self, env, tmp_path: Path, mode: str, *args: str, name: str = "probe"):
        self.out = tmp_path / f"{name}.jsonl"
        self.proc = subprocess.Popen([sys.executable, str(HERE / "probe.py"), mode, "--out", str(self.out), *args],
                                     env=env)
        deadline = time.monotonic() + 30
        while not Path(str(self.out) + ".ready").exists():
            assert self.proc.poll() is None and time.monotonic() < deadline, "probe did not start"
            time.sleep(0.05)

    def finish(self, timeout: float = 30) -> list[dict]:
        try:
            self.proc.wait(timeout=timeout)
        except subprocess.TimeoutExpired:
            self.proc.send_signal(signal.SIGINT)
            self.proc.wait(timeout=10)
        return [json.loads(l) for l in self.out.read_text().splitlines()]


def wait_for_stderr(proc: subprocess.Popen, text: str, timeout_s: float = 60) -> list[str]:
    """Block until `proc` writes a stderr line containing `text` (its own signal that it got there). A thread
    keeps reading stderr into the returned list until the process closes it; read stdout with proc.stdout."""
    lines: queue.Queue = queue.Queue()
    seen: list[str] = []

    def pump() -> None:
        for line in proc.stderr:
            seen.append(line)
            lines.put(line)
    threading.Thread(target=pump, daemon=True).start()
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        try:
            if text in lines.get(timeout=max(0.0, deadline - time.monotonic())):
                return seen
        except queue.Empty:
            break
    raise AssertionError(f"no stderr line with {text!r} within {timeout_s} s: {''.join(seen)[-3000:]}")


def sub_probe(env, tmp_path, mcap: Path, expect: int, extra_topics=()) -> Probe:
    topics = [f"{c.topic}={c.type_name}" for c in read_summary(mcap).channels if c.type_name != conv.TF_TYPE]
    topics += list(extra_topics)
    return Probe(env, tmp_path, "sub", "--topics", *topics, "--expect", str(expect), "--timeout", "60")


def replay(env, mcap: Path, *args: str, timeout: float = 120) -> dict[str, str]:
    res = subprocess.run([EMIFF, "replay", str(mcap), "--wait-subscribers", "15", *args], env=env,
                         capture_output=True, text=True, timeout=timeout)
    assert res.returncode == 0, res.stderr[-3000:]
    return parse_summary(res.stdout)


def parse_summary(stdout: str) -> dict[str, str]:
    line = next(l for l in stdout.splitlines() if l.startswith("replay summary:"))
    return dict(kv.split("=", 1) for kv in line.split(":", 1)[1].split())


def received_by_topic(records: list[dict]) -> dict[str, list[tuple[int, str]]]:
    out = defaultdict(list)
    for r in records:
        out[r["topic"]].append((r["stamp_ns"], r["sha256"]))
    return out


def test_every_message_arrives_in_order_with_clock(ros_domain, tmp_path, small_mcap):
    expected = expected_by_topic(small_mcap)
    n = sum(len(v) for v in expected.values())
    n_stamps = len({t for v in expected.values() for t, _ in v})
    probe = sub_probe(ros_domain, tmp_path, small_mcap, n + n_stamps, ["/clock=rosgraph_msgs/msg/Clock"])
    s = replay(ros_domain, small_mcap, "--rate", "10", "--clock")
    got = received_by_topic(probe.finish())
    assert int(s["messages"]) == n and s["vehicle_frames"] == "3"
    for topic, exp in expected.items():
        assert got[topic] == exp, topic  # every message, in order, byte-identical, with its stamp
    # /clock: one tick per distinct log time, in file order
    clock_ticks = [t for t, _ in got["/clock"]]
    file_order_times = list(dict.fromkeys(m.log_time_ns for m in iter_raw(small_mcap)))
    assert clock_ticks == file_order_times


def test_full_size_pairs_arrive_complete(ros_domain, tmp_path, full_size_mcap):
    from rclpy.serialization import deserialize_message
    from sensor_msgs.msg import CameraInfo
    expected = expected_by_topic(full_size_mcap)
    info = next(m for m in iter_raw(full_size_mcap) if m.topic == conv.VEHICLE_INFO)
    assert (deserialize_message(info.data, CameraInfo).width, deserialize_message(info.data, CameraInfo).height) == (1920, 1080)
    assert max(len(m.data) for m in iter_raw(full_size_mcap)) > 64 * 1024  # fragmented samples
    probe = sub_probe(ros_domain, tmp_path, full_size_mcap, sum(len(v) for v in expected.values()))
    replay(ros_domain, full_size_mcap, "--rate", "2")
    got = received_by_topic(probe.finish())
    for topic, exp in expected.items():
        assert got[topic] == exp, topic


def test_loop_limit_and_topic_selection(ros_domain, tmp_path, small_mcap):
    vehicle = expected_by_topic(small_mcap)[conv.VEHICLE_IMAGE]
    topics = [f"{conv.VEHICLE_IMAGE}=sensor_msgs/msg/CompressedImage", f"{conv.GT_BOXES}=visualization_msgs/msg/MarkerArray"]
    probe = Probe(ros_domain, tmp_path, "sub", "--topics", *topics, "--expect", "10", "--timeout", "60")
    s = replay(ros_domain, small_mcap, "--rate", "20", "--loop", "--limit", "5",
               "--topics", conv.VEHICLE_IMAGE, conv.GT_BOXES)
    got = received_by_topic(probe.finish())
    assert (s["vehicle_frames"], s["passes"], s["messages"]) == ("5", "2", "10")
    assert [h for _, h in got[conv.VEHICLE_IMAGE]] == [h for _, h in (vehicle + vehicle)[:5]]
    assert len(got[conv.GT_BOXES]) == 5 and set(got) == {conv.VEHICLE_IMAGE, conv.GT_BOXES}


def test_lock_step_waits_for_each_response(ros_domain, tmp_path, small_mcap):
    vehicle_stamps = [t for t, _ in expected_by_topic(small_mcap)[conv.VEHICLE_IMAGE]]
    responder = Probe(ros_domain, tmp_path, "respond", "--timeout", "60", "--delay", "0.3", name="responder")
    s = replay(ros_domain, small_mcap, "--rate", "50", "--restamp", "--lock-step", "/vehicle/emiff/detections",
               "--lock-timeout", "20", "--topics", conv.VEHICLE_IMAGE)
    responder.proc.send_signal(signal.SIGINT)
    log = responder.finish()
    assert (s["lock_waits"], s["lock_timeouts"], s["lock_stale"]) == ("3", "0", "0")
    assert len(log) == 3
    # restamped: the stamps the responder answered are publish wall times, not the dataset's
    assert all(r["answered"] not in vehicle_stamps for r in log)
    # lock-step: frame k+1 reached the responder only after it had answered frame k (it waits 0.3 s
    # before answering; without lock-step all 3 frames would be out within 0.1 s)
    for prev, nxt in zip(log, log[1:]):
        assert nxt["recv_ns"] > prev["answered_at_ns"]


def test_readers_waits_for_every_reader_asked_for(ros_domain, tmp_path, small_mcap):
    """--readers TOPIC=2: the replay holds the first frame until a second reader has matched, so a reader that
    comes after the replay matched the first one still gets every message."""
    vehicle = expected_by_topic(small_mcap)[conv.VEHICLE_IMAGE]
    topic = [f"{conv.VEHICLE_IMAGE}=sensor_msgs/msg/CompressedImage"]
    early = Probe(ros_domain, tmp_path, "sub", "--topics", *topic, "--expect", "3", "--timeout", "60", name="early")
    proc = subprocess.Popen([EMIFF, "replay", str(small_mcap), "--rate", "50", "--topics", conv.VEHICLE_IMAGE,
                             "--wait-subscribers", "60", "--readers", f"{conv.VEHICLE_IMAGE}=2"],
                            env=ros_domain, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # the replay has matched the first reader and holds: it says so (without --readers it would be publishing)
    err = wait_for_stderr(proc, f"waiting for readers on {conv.VEHICLE_IMAGE} (1/2 readers)")
    assert proc.poll() is None
    late = Probe(ros_domain, tmp_path, "sub", "--topics", *topic, "--expect", "3", "--timeout", "60", name="late")
    out = proc.stdout.read()
    assert proc.wait(timeout=60) == 0, "".join(err)[-3000:]
    assert parse_summary(out)["messages"] == "3"
    for probe in (early, late):
        assert received_by_topic(probe.finish())[conv.VEHICLE_IMAGE] == vehicle


def test_readers_bad_values_are_one_line(ros_domain, small_mcap):
    for arg, words in (("/vehicle/camera/image/compressed", "expected TOPIC=N"), ("/x=0", "expected TOPIC=N"),
                       ("/not/in/file=2", "not a topic this replay publishes")):
        res = subprocess.run([EMIFF, "replay", str(small_mcap), "--readers", arg, "--wait-subscribers", "0"],
                             env=ros_domain, capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert res.stderr.startswith("emiff replay:") and words in res.stderr and arg in res.stderr, res.stderr


def test_lock_step_timeouts_are_counted(ros_domain, small_mcap):
    s = replay(ros_domain, small_mcap, "--rate", "50", "--lock-step", "/vehicle/emiff/detections",
               "--lock-timeout", "0.3", "--wait-subscribers", "0")
    assert (s["lock_waits"], s["lock_timeouts"], s["vehicle_frames"]) == ("3", "3", "3")


def test_sigterm_stops_cleanly(ros_domain, tmp_path, small_mcap):
    topic = f"{conv.VEHICLE_IMAGE}=sensor_msgs/msg/CompressedImage"
    probe = Probe(ros_domain, tmp_path, "sub", "--topics", topic, "--expect", "1", "--timeout", "60")
    proc = subprocess.Popen([EMIFF, "replay", str(small_mcap), "--loop", "--rate", "1", "--topics",
                             conv.VEHICLE_IMAGE, "--wait-subscribers", "30"],
                            env=ros_domain, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    assert len(probe.finish(timeout=60)) == 1             # it is publishing: stop it in the middle of its loop
    proc.send_signal(signal.SIGTERM)
    out, err = proc.communicate(timeout=30)
    assert proc.returncode == 0, err
    assert int(parse_summary(out)["messages"]) > 0


def test_record_keeps_what_it_got_on_sigint(ros_domain, tmp_path, small_mcap):
    out = tmp_path / "rec.mcap"
    topics = [c.topic for c in read_summary(small_mcap).channels if c.type_name != conv.TF_TYPE]
    rec = subprocess.Popen([EMIFF, "record", *topics, "-o", str(out), "--discover-timeout", "30"],
                           env=ros_domain, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    # a second recorder that ends by itself after 2 vehicle images
    out2 = tmp_path / "rec2.mcap"
    rec2 = subprocess.Popen([EMIFF, "record", conv.VEHICLE_IMAGE, conv.VEHICLE_POSE, "-o", str(out2), "--count", "2",
                             "--count-topic", conv.VEHICLE_IMAGE, "--discover-timeout", "30"],
                            env=ros_domain, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    replay(ros_domain, small_mcap, "--rate", "4")
    assert rec2.wait(timeout=30) == 0, rec2.stderr.read()
    assert sum(1 for m in iter_raw(out2) if m.topic == conv.VEHICLE_IMAGE) == 2
    # the replay exits once its readers acknowledged every sample; the recorder writes what its readers hold
    # when it stops (record._drain), so SIGINT now loses nothing
    rec.send_signal(signal.SIGINT)
    stdout, stderr = rec.communicate(timeout=30)
    assert rec.returncode == 0, stderr
    assert out.exists() and not Path(str(out) + ".partial").exists()
    assert read_summary(out).topic_types() == read_summary(small_mcap).topic_types()
    # log time = the header stamp (first marker's for MarkerArray) = the source log time; bytes identical
    assert expected_by_topic(out) == expected_by_topic(small_mcap)
    assert all(m.publish_time_ns > m.log_time_ns for m in iter_raw(out))  # publish time = receive time (now)


def test_bad_input_is_one_line(ros_domain, tmp_path):
    bad = tmp_path / "bad.mcap"
    bad.write_bytes(b"not an mcap at all")
    for args in ([str(bad)], [str(tmp_path / "missing.mcap")], [str(bad), "--rate", "0"]):
        res = subprocess.run([EMIFF, "replay", *args], env=ros_domain, capture_output=True, text=True, timeout=60)
        assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
        assert res.stderr.startswith("emiff replay:")
    res = subprocess.run([EMIFF, "record", "/nobody/here", "-o", str(tmp_path / "r.mcap"), "--discover-timeout", "0.5"],
                         env=ros_domain, capture_output=True, text=True, timeout=60)
    assert res.returncode == 2 and len(res.stderr.strip().splitlines()) == 1, res.stderr
    assert "/nobody/here" in res.stderr and "no publisher" in res.stderr
    assert not list(tmp_path.glob("r.mcap*"))  # nothing recorded, nothing left
