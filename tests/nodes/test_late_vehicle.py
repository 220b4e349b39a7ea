"""A vehicle node that comes up after the infrastructure node has sent a frame's feature (a late discovery
match under load, a restarted vehicle node): the feature topic is TRANSIENT_LOCAL on both ends
(ros_runtime/qos.py), so the vehicle node still receives that feature and fuses the frame with it instead of
waiting `wait_ms` and going vehicle-only."""
from __future__ import annotations


from tests.nodes.harness import (DIAGNOSTICS, FEATURE, INFRA_INPUTS, VEHICLE_INPUTS, Bus, start_node, stop,
                                 vehicle_diag, wait_ready)

WAIT_MS = 8000.0      # as in test_infra_restart: room for a loaded 2-core machine


def up(proc, name: str, bus: Bus, tmp_path) -> None:
    """Until the node logged ready and our publishers of its inputs are matched."""
    wait_ready(proc, tmp_path / f"{name}.log")
    bus.wait_matched(INFRA_INPUTS if name == "infra" else VEHICLE_INPUTS)


def test_vehicle_node_started_after_the_feature_still_fuses(ros_domain, tiny_set, tmp_path):
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain, tiny_set.mcap)
    infra = start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": ck})
    vehicle = None
    try:
        up(infra, "infra", bus, tmp_path)
        bus.publish_pair(0, sides=("infrastructure",))
        feats = bus.wait_count(FEATURE, 1, timeout_s=120)
        assert feats[0].stamp_ns == bus.infra_stamp(0)           # the feature is out: no vehicle node yet
        vehicle = start_node("vehicle", ros_domain, tmp_path / "vehicle.log",
                             {"checkpoint": ck, "wait_ms": WAIT_MS, "max_age_ms": 200.0})
        up(vehicle, "vehicle", bus, tmp_path)
        stamp = bus.publish_pair(0, sides=("vehicle",))
        diag = bus.wait_count(DIAGNOSTICS, 1, timeout_s=120, name="emiff_vehicle_node")[-1]
        d = vehicle_diag(diag)
        assert diag.stamp_ns == stamp
        assert d.fused and d.feature_stamp_ns == bus.infra_stamp(0), d
        assert d.waited_ms < WAIT_MS, d
        assert len(bus.got[FEATURE]) == 1                        # one frame in, one feature: nothing re-sent live
    finally:
        codes = [stop(p) for p in (infra, vehicle) if p is not None]
        bus.close()
    assert codes == [0, 0]


def test_a_late_vehicle_node_gets_only_the_newest_feature(ros_domain, tiny_set, tmp_path):
    """The infrastructure node's writer keeps one feature (ros_runtime/qos.py FEATURE_PUB, docs/link.md): a
    vehicle node that matches after two features were sent receives the second only, so its frame 0 is not
    fused with feature 0 (with a writer history of 10 it would be), and its frame 1 is fused with feature 1."""
    ck = str(tiny_set.checkpoint)
    bus = Bus(ros_domain, tiny_set.mcap)
    infra = start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": ck})
    vehicle = None
    try:
        up(infra, "infra", bus, tmp_path)
        for k in (0, 1):
            bus.publish_pair(k, sides=("infrastructure",))
            bus.wait_count(FEATURE, k + 1, timeout_s=120)
        vehicle = start_node("vehicle", ros_domain, tmp_path / "vehicle.log",
                             {"checkpoint": ck, "wait_ms": 1000.0, "max_age_ms": 200.0})
        up(vehicle, "vehicle", bus, tmp_path)
        got = []
        for k in (0, 1):
            bus.publish_pair(k, sides=("vehicle",))
            got.append(vehicle_diag(bus.wait_count(DIAGNOSTICS, k + 1, timeout_s=120, name="emiff_vehicle_node")[-1]))
        assert not (got[0].fused and got[0].feature_stamp_ns == bus.infra_stamp(0)), got[0]
        assert got[1].fused and got[1].feature_stamp_ns == bus.infra_stamp(1), got[1]
    finally:
        codes = [stop(p) for p in (infra, vehicle) if p is not None]
        bus.close()
    assert codes == [0, 0]
