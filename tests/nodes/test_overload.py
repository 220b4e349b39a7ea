"""A burst of vehicle frames much faster than the model: every frame either gets its detections message or is
counted as dropped in /diagnostics (frames_dropped), and the compute queue stays bounded (queue_jobs)."""
from __future__ import annotations

import pytest
from rclpy.serialization import deserialize_message

from msg_codec.camera import ns_to_stamp
from replay.mcap_io import msg_class
from tests.nodes.harness import DETECTIONS, DIAGNOSTICS, VEHICLE_INPUTS, Bus, start_node, stop, vehicle_diag, wait_ready

pytestmark = pytest.mark.ros
N = 60


def frame_msgs(bus: Bus, k: int = 0) -> list:
    return [(m.topic, deserialize_message(m.data, msg_class(m.type_name))) for m in bus.pairs[k]
            if m.topic in VEHICLE_INPUTS]


def publish_at(bus: Bus, msgs: list, stamp_ns: int) -> None:
    for topic, msg in msgs:
        msg.header.stamp = ns_to_stamp(stamp_ns)
        bus.pubs[topic].publish(msg)


def test_every_frame_of_a_burst_is_answered_or_counted(ros_domain, tiny_set, tmp_path):
    log = tmp_path / "vehicle.log"
    vehicle = start_node("vehicle", ros_domain, log, {"checkpoint": str(tiny_set.checkpoint), "wait_ms": 0.0,
                                                      "sensor_qos": "reliable"})
    bus = Bus(ros_domain, tiny_set.mcap)
    msgs = frame_msgs(bus)
    base = 1_700_000_000 * 10**9
    try:
        wait_ready(vehicle, log)
        bus.wait_matched(VEHICLE_INPUTS)
        bus.wait_writers([DETECTIONS, DIAGNOSTICS])
        for i in range(N):                                   # as fast as this process can publish
            publish_at(bus, msgs, base + i * 1_000_000)
        while True:                                          # until the node has gone quiet
            n = len(bus.got[DETECTIONS])
            if not bus.wait_for(lambda: len(bus.got[DETECTIONS]) > n, 10.0):
                break
        answered = len(bus.got[DETECTIONS])
        publish_at(bus, msgs, base + 10 * 10**9)              # one more frame reports the totals
        bus.wait_count(DETECTIONS, answered + 1, timeout_s=120)
        diag = vehicle_diag(bus.wait_count(DIAGNOSTICS, answered + 1, timeout_s=60, name="emiff_vehicle_node")[-1])
        depths = [int(vehicle_diag(r)["queue_jobs"]) for r in bus.got[DIAGNOSTICS]
                  if any(s.name == "emiff_vehicle_node" for s in r.msg.status)]
        assert vehicle.poll() is None
    finally:
        rc = stop(vehicle)
        bus.close()
    assert rc == 0
    dropped = int(diag["frames_dropped"])
    assert answered + dropped == N, (answered, dropped, diag)
    assert dropped == int(diag["frames_skipped"]) + int(diag["frames_dropped_overload"]) + int(diag["frames_lost_dds"])
    assert max(depths) <= 8, depths
