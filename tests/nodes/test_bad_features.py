"""Bad feature messages published by the test: one clear error line each in the vehicle node's log, the
node stays up, and that frame runs vehicle-only (boxes equal the offline vehicle-only model's). A good
feature afterwards is fused again (boxes equal the offline fused model's)."""
from __future__ import annotations

import re
import struct
import zlib

import numpy as np

from msg_codec.feature_frame import FeatureFrame, encode_frame, frame_to_msg
from msg_codec.markers import marker_array_to_boxes
from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, VEHICLE_INPUTS, Bus, assert_same_boxes, start_node, stop,
                                 vehicle_diag, wait_ready)

HEADER = 280          # msg_codec/feature_frame.py layout: shape at 12 (4 x u32), version at 4, payload at 280


def real_frame(tiny_set, k: int) -> bytes:
    """The fp32 frame the infrastructure node would send for pair k (computed here with its core)."""
    from emiff_infra_node import core
    cfg, model = core.load_model(str(tiny_set.checkpoint), "", "cpu")
    p = tiny_set.pairs[k]
    inp = core.InfraInput(p.infra_image.read_bytes(), p.infra_cam.K, (p.infra_cam.width, p.infra_cam.height),
                          p.infra_cam.T_world_cam, p.infra_stamp_us * 1000)
    return core.run_infra(cfg, model, inp, k, core.parse_wire("fp32", False)).frame


def recrc(body: bytes) -> bytes:
    """Replace the trailing CRC32 so that only the intended defect remains."""
    return body[:-4] + struct.pack("<I", zlib.crc32(body[:-4]))


def with_shape(frame: bytes, shape: tuple[int, int, int, int]) -> bytes:
    return recrc(frame[:12] + struct.pack("<4I", *shape) + frame[28:])


def bad_frames(good: bytes) -> list[tuple[str, bytes, str]]:
    """(what, bytes, the error class the log line must name) for each defect."""
    nan = bytearray(good)
    nan[HEADER:HEADER + 4] = struct.pack("<f", float("nan"))
    flipped = bytearray(good)
    flipped[HEADER + 5] ^= 0xFF
    wrong_preset = encode_frame(FeatureFrame(np.ones((1, 1, 8, 8), np.float32), np.eye(3), (192, 108), (1.0, 1.0),
                                             (128, 192), np.eye(4), 1))
    return [("truncated", good[:-10], "TruncatedFrame"),
            ("wrong magic", b"XXXX" + good[4:], "BadMagic"),
            ("future version", recrc(good[:4] + struct.pack("<H", 2) + good[6:]), "UnsupportedVersion"),
            ("absurd shape", with_shape(good, (1, 70000, 1, 1)), "ShapeError"),
            ("NaN", recrc(bytes(nan)), "NonFiniteValue"),
            ("bad checksum", bytes(flipped), "ChecksumMismatch"),
            ("100 MB claim", with_shape(good, (1, 1, 5000, 5000)), "LimitExceeded"),
            ("shape of another preset", wrong_preset, "FeatureMismatch")]


def test_bad_feature_messages_cost_one_line_each(ros_domain, tiny_set, tmp_path):
    log = tmp_path / "vehicle.log"
    vehicle = start_node("vehicle", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint), "wait_ms": 500.0})
    bus = Bus(ros_domain, tiny_set.mcap)
    n_good = len(tiny_set.pairs) - 1
    cases = bad_frames(real_frame(tiny_set, 0))
    cases.append(("not an emiff format", b"\xff\xd8 a jpeg", "FormatMismatch"))
    assert len(cases) == n_good
    try:
        wait_ready(vehicle, log)
        bus.wait_matched(VEHICLE_INPUTS + ["/infrastructure/emiff/feature"])
        only = tiny_set.offline(no_infra=True)
        for k, (what, data, _) in enumerate(cases):
            msg = frame_to_msg(data, bus.infra_stamp(k))
            if what == "not an emiff format":
                msg.format = "jpeg"
            bus.feature_pub.publish(msg)
            stamp = bus.publish_pair(k, sides=("vehicle",))
            dets = bus.wait_count(DETECTIONS, k + 1, timeout_s=120)
            diag = vehicle_diag(bus.wait_count(DIAGNOSTICS, k + 1, timeout_s=30, name="emiff_vehicle_node")[-1])
            assert dets[-1].stamp_ns == stamp and not diag.fused, (what, diag)
            boxes, scores, _ = marker_array_to_boxes(dets[-1].msg)
            assert_same_boxes(boxes, scores, only[k], f"{what}: vehicle-only")
        k = n_good                                           # the node is still fine: a good feature fuses
        bus.feature_pub.publish(frame_to_msg(real_frame(tiny_set, k), bus.infra_stamp(k)))
        bus.publish_pair(k, sides=("vehicle",))
        dets = bus.wait_count(DETECTIONS, k + 1, timeout_s=120)
        diag = vehicle_diag(bus.wait_count(DIAGNOSTICS, k + 1, timeout_s=30, name="emiff_vehicle_node")[-1])
        assert diag.fused and diag.count("bad_features") == len(cases), diag
        boxes, scores, _ = marker_array_to_boxes(dets[-1].msg)
        assert_same_boxes(boxes, scores, tiny_set.offline()[k], "good feature after the bad ones")
        assert vehicle.poll() is None
    finally:
        rc = stop(vehicle)
        bus.close()
    assert rc == 0
    lines = [l for l in log.read_text().splitlines() if "bad feature message" in l]
    assert len(lines) == len(cases), "\n".join(lines)
    for (what, _, error), line in zip(cases, lines):       # one line each, in order, naming what was wrong
        assert "[ERROR]" in line and re.search(rf"\b{error}\b", line), (what, line)
    assert "Traceback" not in log.read_text()

