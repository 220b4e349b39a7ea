"""The infrastructure camera's first image may overtake its camera_info and pose (three topics, matched and
delivered independently): the node holds it and sends its feature once both are in, instead of skipping it."""
from __future__ import annotations

import time

from tests.nodes.harness import DIAGNOSTICS, FEATURE, INFRA_INPUTS, Bus, start_node, stop, wait_ready


def test_an_image_before_its_camera_info_and_pose_still_gets_its_feature(ros_domain, tiny_set, tmp_path):
    bus = Bus(ros_domain, tiny_set.mcap)
    infra = start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": str(tiny_set.checkpoint)})
    try:
        wait_ready(infra, tmp_path / "infra.log")
        bus.wait_matched(INFRA_INPUTS)
        side = [m for m in bus.pairs[0] if m.topic.startswith("/infrastructure/")]
        images = [m for m in side if "/image" in m.topic]
        for m in images:                                    # the image first, on its own ...
            bus.pubs[m.topic].publish(m.data)
        time.sleep(1.0)                                     # (taken by the node's executor before the rest)
        for m in side:                                      # ... then camera_info and pose
            if m not in images:
                bus.pubs[m.topic].publish(m.data)
        feats = bus.wait_count(FEATURE, 1, timeout_s=120)
        diag = bus.wait_count(DIAGNOSTICS, 1, timeout_s=60, name="emiff_infra_node")[-1]
    finally:
        code = stop(infra)
        bus.close()
    assert code == 0
    assert feats[0].stamp_ns == bus.infra_stamp(0)
    assert diag.stamp_ns == bus.infra_stamp(0)
    assert "skipped" not in (tmp_path / "infra.log").read_text()
