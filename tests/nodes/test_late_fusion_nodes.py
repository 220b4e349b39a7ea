"""Late fusion over the nodes' topics (`wire:=boxes`): the roadside's pose choice as a plain function, and
replay + infrastructure node (inf_only) + vehicle node (veh_only) as processes in lock-step, whose boxes must
be the offline `emiff eval --late-fusion` ones, frame by frame, with /diagnostics counting the boxes' bytes."""
from __future__ import annotations

import numpy as np
import pytest

from emiff_infra_node.boxes import choose_pose
from tests.nodes.conftest import make_lf_checkpoints

MS = 1_000_000


def poses(*stamps_ms):
    return [(int(s * MS), np.eye(4) * (i + 1)) for i, s in enumerate(stamps_ms)]


def test_choose_pose_takes_the_nearest_sample_once_it_is_known():
    wait, age = 100 * MS, 200 * MS
    # a sample at or after the stamp has come: the nearer of it and the one before
    d = choose_pose(poses(0, 100, 200), 130 * MS, 0, wait, age)
    assert d.action == "run" and d.pose[0] == 100 * MS
    d = choose_pose(poses(0, 100, 200), 170 * MS, 0, wait, age)
    assert d.pose[0] == 200 * MS
    # only older samples: the newest is final when nearer than half the last gap, else wait for the next
    assert choose_pose(poses(0, 100), 140 * MS, 0, wait, age).pose[0] == 100 * MS
    assert choose_pose(poses(0, 100), 160 * MS, 0, wait, age).action == "wait"
    assert choose_pose(poses(0, 100), 160 * MS, wait, wait, age).pose[0] == 100 * MS   # waited long enough
    assert choose_pose(poses(100), 120 * MS, 0, wait, age).action == "wait"           # one sample: no rate yet
    # a gap longer than max_age (the stream paused, a new drive began) is no rate: wait for the next sample
    assert choose_pose(poses(0, 65_000), 65_080 * MS, 0, wait, age).action == "wait"
    # nothing usable
    assert choose_pose([], 0, 0, wait, age).action == "wait"
    assert choose_pose([], 0, wait, wait, age).action == "skip"
    d = choose_pose(poses(0, 1000), 400 * MS, 0, wait, age)
    assert d.action == "skip" and "400 ms" in d.reason


def test_boxes_wire_online_equals_offline_late_fusion(ros_domain, tiny_set, tmp_path):
    import torch
    from emiff_cli.launch import Launcher
    from emiff_core.geometry.boxes import corners_mmdet3d
    from emiff_core.infer import load_model
    from emiff_core.late_fusion import predict_late_fusion
    from msg_codec.markers import marker_array_to_boxes
    from tests.nodes.harness import (DETECTIONS, DIAGNOSTICS, Bus, lockstep_replay, start_node, stop, vehicle_diag,
                                     wait_ready)
    veh, inf = make_lf_checkpoints(tmp_path)
    cpu = torch.device("cpu")
    offline = predict_late_fusion(load_model(veh, cpu), load_model(inf, cpu), tiny_set.pairs, cpu, progress=False)
    want = [offline[p.vehicle_id] for p in tiny_set.pairs]
    assert sum(len(w[2]) for w in want) > 0
    bus = Bus(ros_domain)
    nodes = {"infra": start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": str(inf), "wire": "boxes"}),
             "vehicle": start_node("vehicle", ros_domain, tmp_path / "vehicle.log",
                                   {"checkpoint": str(veh), "wait_ms": 60000.0})}
    replay = lockstep_replay(tiny_set.mcap, ros_domain, tmp_path / "replay.log")
    try:
        for name, proc in nodes.items():
            wait_ready(proc, tmp_path / f"{name}.log")
        bus.wait_writers([DETECTIONS, DIAGNOSTICS])
        assert Launcher([replay]).run() == {"replay": 0}
        dets = bus.wait_count(DETECTIONS, len(tiny_set.pairs), timeout_s=10)
        diags = bus.wait_count(DIAGNOSTICS, len(tiny_set.pairs), timeout_s=10, name="emiff_vehicle_node")
    finally:
        codes = {name: stop(proc) for name, proc in nodes.items()}
        bus.close()
    assert codes == {"infra": 0, "vehicle": 0}
    assert "lock_timeouts=0" in (tmp_path / "replay.log").read_text()
    stamps = [p.vehicle_stamp_us * 1000 for p in tiny_set.pairs]
    assert [d.stamp_ns for d in dets] == stamps
    by_stamp = {r.stamp_ns: vehicle_diag(r) for r in diags}
    for k, (d, (corners, _labels, scores, _ab)) in enumerate(zip(dets, want)):
        boxes, got_scores, _ = marker_array_to_boxes(d.msg)
        assert len(got_scores) == len(scores), f"pair {k}: {len(got_scores)} boxes online, {len(scores)} offline"
        np.testing.assert_allclose(got_scores, scores, atol=1e-4, err_msg=f"pair {k}")
        if len(scores):
            np.testing.assert_allclose(corners_mmdet3d(boxes), corners, atol=1e-4, err_msg=f"pair {k}")
        v = by_stamp[stamps[k]]
        assert v.fused and v.feature_stamp_ns == tiny_set.pairs[k].infra_stamp_us * 1000, v
        # the link carried the roadside's boxes: 64 B each (+ the frame's 164 B of header and CRC)
        assert v.feature_payload_bytes % 64 == 0 and v.feature_frame_bytes == v.feature_payload_bytes + 164
    assert any(by_stamp[s].feature_payload_bytes > 0 for s in stamps)


def test_boxes_wire_needs_an_inf_only_checkpoint(ros_domain, tiny_set, tmp_path):
    from tests.nodes.harness import start_node
    proc = start_node("infra", ros_domain, tmp_path / "infra.log", {"checkpoint": str(tiny_set.checkpoint),
                                                                    "wire": "boxes"})
    assert proc.wait(timeout=120) == 2
    log = (tmp_path / "infra.log").read_text()
    assert "wire boxes" in log and "variant 'emiff'" in log, log[-1500:]


def test_vehicle_decodes_box_frames_only_for_a_veh_only_model():
    from emiff_core.model.config import resolve
    from emiff_vehicle_node.core import FeatureMismatch, InfraBoxes, decode_feature_msg
    from msg_codec.box_frame import BOXES_FORMAT, BoxFrame, encode_boxes
    from msg_codec.errors import CodecError
    boxes = np.array([[10.0, 2.0, -1.0, 4.2, 1.8, 1.5, 0.3], [30.0, -5.0, -1.0, 4.0, 1.9, 1.6, -1.2]])
    data = encode_boxes(BoxFrame(boxes, np.array([0.9, 0.5]), np.eye(4), 1_000, 990, 3))
    got = decode_feature_msg(BOXES_FORMAT, data, resolve("tiny", "veh_only"))
    assert isinstance(got, InfraBoxes) and got.stamp_ns == 1_000 and got.payload_bytes == 128
    assert np.array_equal(got.boxes.boxes, boxes) and got.frame_bytes == len(data) == 128 + 164
    with pytest.raises(FeatureMismatch, match="variant 'emiff'.*veh_only"):
        decode_feature_msg(BOXES_FORMAT, data, resolve("tiny", "emiff"))
    with pytest.raises(CodecError):
        decode_feature_msg(BOXES_FORMAT, data[:-1], resolve("tiny", "veh_only"))
