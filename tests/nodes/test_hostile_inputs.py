"""Hostile inputs over ROS: an image that resizes to zero width (2x1000 at the tiny preset), a pose of 1e308 m,
a flood of garbage features. Each costs its frame (one rate-limited error line), never the process; a failed
vehicle frame is an ERROR status in /diagnostics (frames_failed), not a vehicle-only frame."""
from __future__ import annotations

import time

import cv2
import numpy as np
import pytest
from rclpy.serialization import deserialize_message
from sensor_msgs.msg import CompressedImage
from geometry_msgs.msg import PoseStamped

from msg_codec.feature_frame import frame_to_msg
from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, FEATURE, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node,
                                 stop, vehicle_diag, wait_ready)

pytestmark = pytest.mark.ros
THIN_JPEG = cv2.imencode(".jpg", np.full((1000, 2, 3), 128, np.uint8))[1].tobytes()   # 2 wide, 1000 high


def publish_with(bus: Bus, k: int, side: str, replace: dict) -> None:
    """Pair k's messages of one side, with the messages of the topics in `replace` changed by a function."""
    for m in bus.pairs[k]:
        if not m.topic.startswith(f"/{side}/"):
            continue
        if m.topic in replace:
            bus.pubs[m.topic].publish(replace[m.topic](m.data))
        else:
            bus.pubs[m.topic].publish(m.data)


def thin_image(data: bytes) -> CompressedImage:
    msg = deserialize_message(data, CompressedImage)
    msg.data = THIN_JPEG
    return msg


def far_pose(data: bytes) -> PoseStamped:
    msg = deserialize_message(data, PoseStamped)
    msg.pose.position.x = 1e308
    return msg


def test_infra_node_survives_a_zero_width_image(ros_domain, tiny_set, tmp_path):
    log = tmp_path / "infra.log"
    infra = start_node("infra", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint)})
    bus = Bus(ros_domain, tiny_set.mcap)
    try:
        wait_ready(infra, log)
        bus.wait_matched(INFRA_INPUTS)
        bus.wait_writers([FEATURE])
        publish_with(bus, 0, "infrastructure", {INFRA_INPUTS[0]: thin_image})
        bus.until_feature(1)                      # the node is still up and makes features of good frames
        assert infra.poll() is None
        assert all(r.stamp_ns != bus.infra_stamp(0) for r in bus.got[FEATURE]), "a feature of the bad frame"
    finally:
        rc = stop(infra)
        bus.close()
    text = log.read_text()
    assert rc == 0, text[-2000:]
    lines = [l for l in text.splitlines() if "skipped" in l and "ImageError" in l]
    assert len(lines) == 1 and "resizes to 0x" in lines[0], text[-2000:]
    assert "Traceback" not in text


def test_vehicle_node_reports_failed_frames_as_errors(ros_domain, tiny_set, tmp_path):
    log = tmp_path / "vehicle.log"
    vehicle = start_node("vehicle", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint), "wait_ms": 200.0})
    bus = Bus(ros_domain, tiny_set.mcap)
    try:
        wait_ready(vehicle, log)
        bus.wait_matched(VEHICLE_INPUTS + [FEATURE])
        bus.wait_writers([DETECTIONS, DIAGNOSTICS])
        publish_with(bus, 0, "vehicle", {VEHICLE_INPUTS[0]: thin_image})
        publish_with(bus, 1, "vehicle", {"/vehicle/pose": far_pose})
        bus.publish_pair(2, sides=("vehicle",))
        dets = bus.wait_count(DETECTIONS, 3, timeout_s=120)
        diags = bus.wait_count(DIAGNOSTICS, 3, timeout_s=30, name="emiff_vehicle_node")
        assert vehicle.poll() is None
    finally:
        rc = stop(vehicle)
        bus.close()
    assert rc == 0
    levels = [r.msg.status[0].level for r in diags[:3]]
    assert levels == [b"\x02", b"\x01", b"\x01"], levels           # ERROR, then vehicle-only WARNs
    last = vehicle_diag(diags[2])
    # the 1e308 pose is refused as an input (one line); frame 1 then takes its pose from the buffer's neighbours
    assert last["frames_failed"] == "1" and last["bad_inputs"] == "1" and last["frames_vehicle_only"] == "2", last
    assert "ImageError" in vehicle_diag(diags[0])["error"]
    assert len(dets[0].msg.markers) == 1                            # the DELETEALL marker only: no boxes
    assert any("pose position" in l and "[ERROR]" in l for l in log.read_text().splitlines())
    assert "Traceback" not in log.read_text()


def test_a_flood_of_garbage_features_costs_few_lines(ros_domain, tiny_set, tmp_path):
    log = tmp_path / "vehicle.log"
    vehicle = start_node("vehicle", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint), "wait_ms": 200.0})
    bus = Bus(ros_domain, tiny_set.mcap)
    n = 300
    try:
        wait_ready(vehicle, log)
        bus.wait_matched(VEHICLE_INPUTS + [FEATURE])
        t0 = time.monotonic()
        for i in range(n):                         # ~100 per second for 3 s
            bus.feature_pub.publish(frame_to_msg(b"EMIF garbage %d" % i, 1000 + i))
            time.sleep(0.01)
        bus.publish_pair(0, sides=("vehicle",))
        diag = vehicle_diag(bus.wait_count(DIAGNOSTICS, 1, timeout_s=120, name="emiff_vehicle_node")[-1])
        elapsed_s = time.monotonic() - t0
        assert vehicle.poll() is None
    finally:
        rc = stop(vehicle)
        bus.close()
    assert rc == 0
    lines = [l for l in log.read_text().splitlines() if "bad feature message" in l]
    got = int(diag["bad_features"])
    assert got > 40, diag            # the node saw the flood (a keep-last reader may drop some)
    assert len(lines) <= 10 + elapsed_s + 1, (len(lines), elapsed_s)    # burst 10, then one per second
    assert any("suppressed" in l for l in lines), lines
