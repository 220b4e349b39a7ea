"""replay + infrastructure node + vehicle node as separate processes, lock-step replay: one
detections message per vehicle frame, in order, stamp = vehicle stamp, boxes equal to the offline model's
(fused, int8 per-channel wire with zstd) and /diagnostics saying fused with the pair's own feature."""
from __future__ import annotations

from emiff_cli.launch import Launcher
from msg_codec.markers import marker_array_to_boxes
from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, Bus, assert_same_boxes, lockstep_replay, start_node, stop,
                                 vehicle_diag, wait_ready)

WIRE = "int8-per-channel"


def test_lockstep_online_equals_offline(ros_domain, tiny_set, tmp_path):
    import numpy as np
    # a non-rigid infrastructure camera, as released: it travels as pose + CameraInfo r (docs/dataset.md)
    assert all(abs(np.linalg.det(p.E_i[:3, :3]) - 0.81) < 1e-3 for p in tiny_set.pairs)
    bus = Bus(ros_domain)  # listens only: detections and diagnostics
    ck = str(tiny_set.checkpoint)
    nodes = {"infra": start_node("infra", ros_domain, tmp_path / "infra.log",
                                 {"checkpoint": ck, "preset": "tiny", "wire": WIRE, "zstd": True}),
             "vehicle": start_node("vehicle", ros_domain, tmp_path / "vehicle.log",
                                   {"checkpoint": ck, "wait_ms": 60000.0, "ahead": True})}   # work ahead: same boxes
    replay = lockstep_replay(tiny_set.mcap, ros_domain, tmp_path / "replay.log")
    try:
        for name, proc in nodes.items():
            wait_ready(proc, tmp_path / f"{name}.log")
        bus.wait_writers([DETECTIONS, DIAGNOSTICS])         # our listener must not miss the first frame
        launcher = Launcher([replay])
        codes = launcher.run()                              # ends when the replay has played every pair
        assert codes == {"replay": 0}
        dets = bus.wait_count(DETECTIONS, len(tiny_set.pairs), timeout_s=10)
        diags = bus.wait_count(DIAGNOSTICS, len(tiny_set.pairs), timeout_s=10, name="emiff_vehicle_node")
    finally:
        node_codes = {name: stop(proc) for name, proc in nodes.items()}
        bus.close()
    assert node_codes == {"infra": 0, "vehicle": 0}          # SIGINT handled: clean exit 0
    replay_log = (tmp_path / "replay.log").read_text()
    assert "lock_timeouts=0" in replay_log, replay_log[-2000:]
    want_stamps = [p.vehicle_stamp_us * 1000 for p in tiny_set.pairs]
    assert [d.stamp_ns for d in dets] == want_stamps            # exactly one per frame, in order
    offline = tiny_set.offline(WIRE)
    assert sum(len(o) for o in offline) > 0
    for k, (d, want) in enumerate(zip(dets, offline)):
        boxes, scores, stamp = marker_array_to_boxes(d.msg)
        assert stamp == want_stamps[k]
        assert_same_boxes(boxes, scores, want, f"pair {k}")
    by_stamp = {r.stamp_ns: vehicle_diag(r) for r in diags}
    for k, p in enumerate(tiny_set.pairs):
        v = by_stamp[want_stamps[k]]
        assert v.fused and v.reason == "fused", v
        assert v.feature_stamp_ns == p.infra_stamp_us * 1000   # the pair's own feature
        assert v.boxes == len(offline[k])
    ahead = [v for v in by_stamp.values() if v.timings_ms.get("vehicle_feature_ms", 0) > 0
             or v.timings_ms.get("infra_scales_ms", 0) > 0]
    assert ahead, "no frame used a stage computed ahead"
