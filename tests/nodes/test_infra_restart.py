"""The infrastructure node killed mid-stream: the vehicle node goes on vehicle-only after wait_ms
(diagnostics say so, one detections message per frame still), and fuses again when a new infrastructure
node comes up. The test publishes the pairs itself (Bus), one frame at a time."""
from __future__ import annotations

import signal


from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, FRAMES_PER_SCENE, FEATURE, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node, stop,
                                 vehicle_diag, wait_ready)

WAIT_MS = 8000.0      # generous: a loaded 2-core CI machine must still fuse within it


def frame(bus: Bus, k: int, n_before: int) -> dict[str, str]:
    """Publish pair k, wait for its detections and the vehicle node's diagnostics; returns those."""
    stamp = bus.publish_pair(k)
    dets = bus.wait_count(DETECTIONS, n_before + 1, timeout_s=120)
    assert len(dets) == n_before + 1 and dets[-1].stamp_ns == stamp
    diags = bus.wait_count(DIAGNOSTICS, n_before + 1, timeout_s=30, name="emiff_vehicle_node")
    assert diags[-1].stamp_ns == stamp
    return vehicle_diag(diags[-1])


def test_infra_killed_then_restarted(ros_domain, tiny_set, tmp_path):
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain, tiny_set.mcap)
    vehicle = start_node("vehicle", ros_domain, tmp_path / "vehicle.log",
                         {"checkpoint": ck, "wait_ms": WAIT_MS, "max_age_ms": 200.0})
    infra = start_node("infra", ros_domain, tmp_path / "infra1.log", {"checkpoint": ck})
    try:
        wait_ready(vehicle, tmp_path / "vehicle.log")
        wait_ready(infra, tmp_path / "infra1.log")
        bus.wait_matched(VEHICLE_INPUTS + INFRA_INPUTS)
        bus.until_feature(FRAMES_PER_SCENE - 1)              # 300+ ms after pairs 0 and 1: never used by them
        n = 0
        for k in (0, 1):                                     # scene 0: fused with the pair's own feature
            d = frame(bus, k, n)
            n += 1
            assert d.fused and d.feature_stamp_ns == bus.infra_stamp(k), d
        infra.send_signal(signal.SIGKILL)                    # a crash, not a clean stop
        infra.wait(timeout=30)
        for k in (FRAMES_PER_SCENE, FRAMES_PER_SCENE + 1):   # scene 1 (no old feature within max_age)
            d = frame(bus, k, n)
            n += 1
            assert not d.fused and d.reason == "no feature within max_age after wait", d
            assert d.waited_ms >= WAIT_MS          # it gave the feature its wait_ms, then went on
            assert d.feature_payload_bytes == 0
        infra = start_node("infra", ros_domain, tmp_path / "infra2.log", {"checkpoint": ck})
        wait_ready(infra, tmp_path / "infra2.log")
        bus.until_feature(2)                                 # scene 0: a minute away from scene 1
        d = frame(bus, FRAMES_PER_SCENE + 2, n)
        seen = [(r.stamp_ns, r.recv_ns) for r in bus.got[FEATURE]]      # for the failure message
        dets = [(r.stamp_ns, r.recv_ns) for r in bus.got[DETECTIONS]]
        assert d.fused and d.feature_stamp_ns == bus.infra_stamp(FRAMES_PER_SCENE + 2), (d, seen, dets)
        assert d.count("frames_fused") == 3 and d.count("frames_vehicle_only") == 2
        assert vehicle.poll() is None
    finally:
        codes = [stop(p) for p in (infra, vehicle)]
        bus.close()
    assert codes == [0, 0]
