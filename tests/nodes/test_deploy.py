"""The nodes as a ROS user deploys them, with real processes on the test's own ROS domain:
a camera driver publishing with the sensor-data QoS (BEST_EFFORT), a recording replayed to a fresh vehicle
node with the QoS it recorded, the vehicle pose from a 100 Hz localization stream on its own stamps, a
namespaced pair of nodes with the shipped YAML, runtime parameter changes, and bad parameters."""
from __future__ import annotations

import signal
import subprocess
import sys
import time
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from msg_codec.markers import marker_array_to_boxes
from msg_codec.qos import SENSOR_DATA, parse_offered_qos
from replay.convert import GT_BOXES, TOPIC_TYPES, VEHICLE_IMAGE, VEHICLE_POSE
from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, FEATURE, INFRA_INPUTS, REPO, VEHICLE_INPUTS, Bus,
                                 start_node, stop, vehicle_diag, wait_ready)

pytestmark = pytest.mark.ros
EMIFF = [sys.executable, "-m", "emiff_cli"]
INPUTS = [t for t in TOPIC_TYPES if t != GT_BOXES]
SCENE = 5                     # the tiny set's first scene: pairs 0..4, 100 ms apart
WAIT_MS = 8000.0              # every frame waits for its own feature, even on a loaded 2-core machine
# 100 Hz poses 7 ms off the image stamps vs poses at the image stamps: the same boxes within these
# (the node interpolates between poses that were themselves interpolated: millimetres of pose difference)
BOX_TOL_M, YAW_TOL_RAD, SCORE_TOL = 0.02, 0.005, 0.01


def _readers(bus: Bus, topics: list[str], n: int, timeout_s: float = 120.0) -> None:
    deadline = time.monotonic() + timeout_s
    while any(bus.pubs[t].get_subscription_count() < n for t in topics):
        assert time.monotonic() < deadline, {t: bus.pubs[t].get_subscription_count() for t in topics}
        time.sleep(0.05)


def _channels(path: Path) -> dict[str, dict[str, str]]:
    with open(path, "rb") as f:
        return {c.topic: dict(c.metadata) for c in make_reader(f).get_summary().channels.values()}


def _decoded(path: Path, topic: str) -> list:
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        return [m for _, _, _, m in reader.iter_decoded_messages(topics=[topic], log_time_order=False)]


def _fused_frames(bus: Bus, stamps: list[int]) -> dict[int, dict[str, str]]:
    """The vehicle node's diagnostics of these stamps (waits for all of them)."""
    def mine() -> dict[int, dict[str, str]]:
        return {r.stamp_ns: vehicle_diag(r) for r in bus.got[DIAGNOSTICS]
                if r.stamp_ns in stamps and r.msg.status[0].name == "emiff_vehicle_node"}
    assert bus.wait_for(lambda: len(mine()) == len(stamps), 120), sorted(mine())
    return mine()


def test_best_effort_driver_drives_both_nodes_and_the_recording_replays_fused(ros_domain, tiny_set, tmp_path):
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain, tiny_set.mcap, pub_qos=SENSOR_DATA)      # a camera driver's QoS: BEST_EFFORT, depth 5
    rec_path = tmp_path / "rec.mcap"
    be = {"checkpoint": ck, "sensor_qos": "best_effort"}            # the nodes' default
    infra = start_node("infra", ros_domain, tmp_path / "infra.log", be)
    vehicle = start_node("vehicle", ros_domain, tmp_path / "vehicle.log", {**be, "wait_ms": WAIT_MS})
    rec = subprocess.Popen([*EMIFF, "record", FEATURE, *VEHICLE_INPUTS, "-o", str(rec_path), "--discover-timeout", "120"],
                           env=ros_domain, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
    vehicle2 = None
    try:
        wait_ready(infra, tmp_path / "infra.log")
        wait_ready(vehicle, tmp_path / "vehicle.log")
        _readers(bus, INFRA_INPUTS, 1)
        _readers(bus, VEHICLE_INPUTS, 2)                          # the vehicle node and the recorder
        # best effort: what a writer sends before the reader has matched it too is lost, so pair 0 warms up
        warm = bus.publish_pair(0)
        for _ in range(5):
            if bus.wait_for(lambda: any(r.stamp_ns == warm for r in bus.got[DETECTIONS]), 30):
                break
            bus.publish_pair(0)
        stamps = []
        for k in range(1, SCENE):
            n = len(bus.got[DETECTIONS])
            stamps.append(bus.publish_pair(k))
            bus.wait_count(DETECTIONS, n + 1, timeout_s=120)
        live = _fused_frames(bus, stamps)
        for k, s in enumerate(stamps, start=1):
            assert live[s]["fused"] == "1" and int(live[s]["feature_stamp_ns"]) == bus.infra_stamp(k), live[s]
        time.sleep(1.0)                                           # the recorder writes what it received
        rec.send_signal(signal.SIGINT)
        assert rec.wait(timeout=60) == 0, rec.stderr.read()
        assert stop(vehicle) == 0 and stop(infra) == 0

        # the recording stores each channel's offered QoS as rosbag2 does, and TF derived from the poses
        meta = _channels(rec_path)
        (img_qos,) = parse_offered_qos(meta[VEHICLE_IMAGE]["offered_qos_profiles"])
        (feat_qos,) = parse_offered_qos(meta[FEATURE]["offered_qos_profiles"])
        # (discovery carries reliability and durability, not the history depth: rosbag2 records depth 0 too)
        assert (img_qos.reliability.name, img_qos.durability.name) == ("BEST_EFFORT", "VOLATILE")
        assert (feat_qos.reliability.name, feat_qos.durability.name) == ("RELIABLE", "TRANSIENT_LOCAL")
        tf = _decoded(rec_path, "/tf")
        poses = {t.header.stamp.sec * 10**9 + t.header.stamp.nanosec: t for m in tf for t in m.transforms}
        assert set(stamps) <= set(poses) and {t.child_frame_id for t in poses.values()} == {"vehicle_lidar"}
        for k, s in enumerate(stamps, start=1):
            want = tiny_set.pairs[k].T_world_vehicle_lidar
            np.testing.assert_allclose([poses[s].transform.translation.x, poses[s].transform.translation.y],
                                       want[:2, 3], atol=1e-9)
        static = _decoded(rec_path, "/tf_static")[-1].transforms
        assert [(t.header.frame_id, t.child_frame_id) for t in static] == [("vehicle_lidar", "vehicle_camera")]

        # replayed (with the recorded QoS) to a fresh vehicle node: every frame fuses again
        vehicle2 = start_node("vehicle", ros_domain, tmp_path / "vehicle2.log", {**be, "wait_ms": WAIT_MS})
        wait_ready(vehicle2, tmp_path / "vehicle2.log")
        n_diag = len(bus.got[DIAGNOSTICS])
        res = subprocess.run([*EMIFF, "replay", str(rec_path), "--wait-subscribers", "120"], env=ros_domain,
                             cwd=REPO, capture_output=True, text=True, timeout=300)
        assert res.returncode == 0, res.stderr[-3000:]
        assert "not published (message package not installed): /tf" in res.stdout + res.stderr

        def replayed_now() -> dict[int, dict[str, str]]:
            return {r.stamp_ns: vehicle_diag(r) for r in bus.got[DIAGNOSTICS][n_diag:]
                    if r.msg.status[0].name == "emiff_vehicle_node"}
        # every replayed frame (pair 0 may have been recorded more than once: the warm-up)
        assert bus.wait_for(lambda: set(stamps) <= set(replayed_now()), 120), sorted(replayed_now())
        replayed = replayed_now()
        assert all(d["fused"] == "1" for d in replayed.values()), replayed
    finally:
        codes = [stop(p) for p in (infra, vehicle, vehicle2) if p is not None]
        if rec.poll() is None:
            rec.kill()
        bus.close()
    assert codes == [0, 0, 0]


def _lockstep_replay(env, mcap: Path, *extra: str) -> str:
    res = subprocess.run([*EMIFF, "replay", str(mcap), "--topics", *INPUTS, "--lock-step", DETECTIONS, "--rate", "1000",
                          "--wait-subscribers", "120", "--lock-timeout", "120", *extra], env=env, cwd=REPO,
                         capture_output=True, text=True, timeout=600)
    assert res.returncode == 0 and "lock_timeouts=0" in res.stdout, res.stdout[-2000:] + res.stderr[-2000:]
    return res.stdout


def test_100hz_offset_poses_give_the_same_boxes_as_equal_stamps(ros_domain, tiny_set, tmp_path):
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain)
    nodes = {"infra": start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": ck}),
             "vehicle": start_node("vehicle", ros_domain, tmp_path / "vehicle.log", {"checkpoint": ck, "wait_ms": 60000.0})}
    n = len(tiny_set.pairs)
    try:
        for name, proc in nodes.items():
            wait_ready(proc, tmp_path / f"{name}.log")
        bus.wait_writers([DETECTIONS, DIAGNOSTICS])
        # offset poses first: the vehicle node has then never seen a pose at an image stamp
        out = _lockstep_replay(ros_domain, tiny_set.mcap, "--pose-rate", "100", "--pose-offset-ms", "7")
        assert f"{VEHICLE_POSE}" in out and f"vehicle_frames={n}" in out
        _lockstep_replay(ros_domain, tiny_set.mcap)
        dets = bus.wait_count(DETECTIONS, 2 * n, timeout_s=60)
        diags = [vehicle_diag(r) for r in bus.wait_count(DIAGNOSTICS, 2 * n, 60, "emiff_vehicle_node")]
    finally:
        codes = {name: stop(proc) for name, proc in nodes.items()}
        bus.close()
    assert codes == {"infra": 0, "vehicle": 0}
    assert [d["pose"] for d in diags] == ["interpolated"] * n + ["exact"] * n
    assert all(float(d["pose_gap_ms"]) == 10.0 for d in diags[:n]) and all(d["fused"] == "1" for d in diags)
    assert sum(len(marker_array_to_boxes(d.msg)[0]) for d in dets[n:]) > 0
    for k in range(n):
        (b1, s1, t1), (b0, s0, t0) = marker_array_to_boxes(dets[k].msg), marker_array_to_boxes(dets[n + k].msg)
        assert t1 == t0 == tiny_set.pairs[k].vehicle_stamp_us * 1000 and len(b1) == len(b0), (k, len(b1), len(b0))
        np.testing.assert_allclose(b1[:, :6], b0[:, :6], atol=BOX_TOL_M, err_msg=f"pair {k}")
        np.testing.assert_allclose(np.remainder(b1[:, 6] - b0[:, 6] + np.pi, 2 * np.pi) - np.pi, 0, atol=YAW_TOL_RAD)
        np.testing.assert_allclose(s1, s0, atol=SCORE_TOL)


def _set_params(node, target: str, values: dict) -> list:
    from rclpy.parameter import Parameter
    from rclpy.parameter_client import AsyncParameterClient
    client = AsyncParameterClient(node, target)
    assert client.wait_for_services(timeout_sec=60.0), f"no parameter services on {target}"
    future = client.set_parameters([Parameter(k, value=v) for k, v in values.items()])
    deadline = time.monotonic() + 60
    while not future.done():
        assert time.monotonic() < deadline, "set_parameters timed out"
        time.sleep(0.05)
    return future.result().results


def test_namespaced_pair_with_the_shipped_yaml_and_runtime_parameters(ros_domain, tiny_set, tmp_path):
    ck = str(tiny_set.checkpoint)
    ns = ("-r", "__ns:=/rsu7")
    infra = start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": ck},
                       ros_args=(*ns, "--params-file", str(REPO / "config/infra_node.yaml")))
    vehicle = start_node("vehicle", ros_domain, tmp_path / "vehicle.log", {"checkpoint": ck, "max_age_ms": 200, "wait_ms": 60000.0},  # an int for a float
                         ros_args=(*ns, "--params-file", str(REPO / "config/vehicle_node.yaml")))
    bus = Bus(ros_domain)
    echo = None
    try:
        wait_ready(infra, tmp_path / "infra.log")
        wait_ready(vehicle, tmp_path / "vehicle.log")
        ready = (tmp_path / "vehicle.log").read_text()
        assert "/rsu7/vehicle/camera/image/compressed -> /rsu7/vehicle/emiff/detections" in ready
        assert "preset tiny" in ready and "max_age_ms 200.0" in ready
        echo = subprocess.Popen([*EMIFF, "topic", "echo", DIAGNOSTICS, "--count", "2", "--discover-timeout", "60"],
                                env=ros_domain, cwd=REPO, stdout=subprocess.PIPE, stderr=subprocess.PIPE, text=True)
        time.sleep(3.0)                                      # the echo tool matches /diagnostics first
        out = _lockstep_replay(ros_domain, tiny_set.mcap, "--namespace", "/rsu7", "--limit", "3",
                               "--lock-step", "/rsu7/vehicle/emiff/detections")
        assert "vehicle_frames=3" in out
        diags = [vehicle_diag(r) for r in bus.wait_count(DIAGNOSTICS, 3, 60, "emiff_vehicle_node")]
        assert all(d["fused"] == "1" for d in diags), diags
        printed, _ = echo.communicate(timeout=60)
        assert "hardware_id" in printed and "  frame_ms: " in printed and "  model_ms: " in printed, printed
        # runtime changes: applied where safe, refused with the reason otherwise
        (ok,) = _set_params(bus.node, "/rsu7/emiff_vehicle_node", {"max_age_ms": 150.0})
        assert ok.successful
        (no,) = _set_params(bus.node, "/rsu7/emiff_vehicle_node", {"checkpoint": "/elsewhere.pt"})
        assert not no.successful and "restart the node" in no.reason
        (bad,) = _set_params(bus.node, "/rsu7/emiff_vehicle_node", {"wait_ms": "soon"})
        assert not bad.successful and "parameter wait_ms: 'soon' (str): expected a number" in bad.reason
        assert "parameter max_age_ms := 150.0" in (tmp_path / "vehicle.log").read_text()
    finally:
        codes = [stop(p) for p in (infra, vehicle)]
        if echo is not None and echo.poll() is None:
            echo.kill()
        bus.close()
    assert codes == [0, 0]


@pytest.mark.parametrize("kind,param,value,want", [
    ("vehicle", "max_age_ms", "abc", "parameter max_age_ms: 'abc' (str): expected a number"),
    ("vehicle", "pose_buffer", "1.5", "parameter pose_buffer: 1.5 (float): expected an integer"),
    ("vehicle", "sensor_qos", "fast", "parameter sensor_qos: 'fast': expected one of best_effort, reliable"),
    ("infra", "wire", "int4", "parameter wire: 'int4': expected one of fp32"),
    ("infra", "zstd", "2", "parameter zstd: 2 (int): expected a boolean"),
])
def test_bad_parameter_is_one_line_and_exit_2(ros_domain, kind, param, value, want):
    res = subprocess.run([sys.executable, "-m", f"emiff_{kind}_node", "--ros-args", "-p", f"{param}:={value}"],
                         env=ros_domain, cwd=REPO, capture_output=True, text=True, timeout=120)
    err = [line for line in res.stderr.splitlines() if line.strip()]
    assert res.returncode == 2 and len(err) == 1 and err[0].startswith(f"emiff_{kind}_node: {want}"), res.stderr


@pytest.mark.parametrize("args,want", [
    (["--qos", "fast"], "--qos 'fast': expected [TOPIC=]PROFILE with PROFILE one of recorded, reliable"),
    (["--namespace", "rsu7"], "--namespace 'rsu7': expected an absolute ROS namespace"),
    (["--pose-rate", "0"], "--pose-rate 0.0: expected a positive rate in Hz"),
])
def test_bad_replay_options_are_one_line(ros_domain, tiny_set, args, want):
    res = subprocess.run([*EMIFF, "replay", str(tiny_set.mcap), *args], env=ros_domain, cwd=REPO,
                         capture_output=True, text=True, timeout=120)
    assert res.returncode == 2 and res.stderr.startswith("emiff replay: ")
    assert len(res.stderr.strip().splitlines()) == 1 and want in res.stderr, res.stderr
