"""MarkerArray, CameraInfo, PoseStamped, stamps and diagnostics: round trips through real rclpy CDR."""
from __future__ import annotations

import math

import numpy as np
import pytest
from diagnostic_msgs.msg import DiagnosticArray
from geometry_msgs.msg import PoseStamped
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo
from visualization_msgs.msg import Marker, MarkerArray

from msg_codec.camera import (camera_info_arrays, camera_info_msg, nearest_rotation, ns_to_stamp, pose_msg,
                              pose_to_T, quat_to_rotation, rotation_to_quat, stamp_to_ns)
from msg_codec.diagnostics import Level, diagnostic_array, diagnostic_values
from msg_codec.errors import InvalidValue, MarkerError, MessageFieldError
from msg_codec.markers import LABELS_NS, boxes_to_marker_array, marker_array_to_boxes

STAMP = 1626155123456789012


def cdr(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def random_boxes(n, seed=0):
    rng = np.random.default_rng(seed)
    b = np.column_stack([rng.uniform(0, 90, n), rng.uniform(-40, 40, n), rng.uniform(-3, 1, n),
                         rng.uniform(3, 6, n), rng.uniform(1.5, 2.2, n), rng.uniform(1.4, 2, n),
                         rng.uniform(-3.14, 3.14, n)])
    b[0, 6], b[1, 6] = 3.5, -math.pi                      # out of range, and the wrap edge
    return b, rng.uniform(0, 1, n)


def wrap(a):
    return (np.asarray(a) + np.pi) % (2 * np.pi) - np.pi


# ---- markers -----------------------------------------------------------------------------------------------------
@pytest.mark.parametrize("labels", [False, True])
def test_marker_round_trip(labels):
    boxes, scores = random_boxes(6)
    msg = cdr(boxes_to_marker_array(boxes, scores, STAMP, labels=labels))
    m = msg.markers
    assert m[0].action == Marker.DELETEALL and len(m) == 1 + 6 * (2 if labels else 1)
    cubes = m[1:7]
    assert [c.type for c in cubes] == [Marker.CUBE] * 6 and [c.id for c in cubes] == list(range(6))
    assert {c.ns for c in cubes} == {"car"} and {c.header.frame_id for c in m} == {"vehicle_lidar"}
    assert all(c.color.a > 0 for c in cubes)
    if labels:
        assert {t.ns for t in m[7:]} == {LABELS_NS} and {t.type for t in m[7:]} == {Marker.TEXT_VIEW_FACING}
    got, got_scores, stamp = marker_array_to_boxes(msg)
    assert stamp == STAMP
    assert np.array_equal(got[:, :6], boxes[:, :6])                       # float64 fields: exact
    assert np.array_equal(got_scores, scores)                             # repr(float): exact
    dyaw = wrap(got[:, 6] - boxes[:, 6])
    assert np.abs(dyaw).max() < 1e-12 and (got[:, 6] >= -np.pi).all() and (got[:, 6] < np.pi).all()


def test_empty_detections():
    msg = cdr(boxes_to_marker_array(np.zeros((0, 7)), np.zeros(0), STAMP))
    assert len(msg.markers) == 1 and msg.markers[0].action == Marker.DELETEALL
    boxes, scores, stamp = marker_array_to_boxes(msg)
    assert boxes.shape == (0, 7) and scores.shape == (0,) and stamp == STAMP
    with pytest.raises(MarkerError, match="empty"):
        marker_array_to_boxes(MarkerArray())


def test_bad_markers_name_the_index():
    boxes, scores = random_boxes(4)

    def broken(fn):
        msg = boxes_to_marker_array(boxes, scores, STAMP)
        fn(msg.markers[3])
        return cdr(msg)

    cases = [(lambda mk: setattr(mk, "type", Marker.SPHERE), "type 2"),
             (lambda mk: setattr(mk.pose.position, "x", float("nan")), "non-finite"),
             (lambda mk: setattr(mk, "text", "abc"), "'abc' is not a score"),
             (lambda mk: setattr(mk, "text", "inf"), "not finite"),
             (lambda mk: setattr(mk.pose.orientation, "x", 0.5), "not a yaw")]
    for fn, match in cases:
        with pytest.raises(MarkerError, match=match) as info:
            marker_array_to_boxes(broken(fn))
        assert str(info.value).startswith("marker 3 ")


def test_encode_rejects_bad_boxes():
    boxes, scores = random_boxes(3)
    with pytest.raises(InvalidValue):
        boxes_to_marker_array(boxes[:, :6], scores, STAMP)
    with pytest.raises(InvalidValue):
        boxes_to_marker_array(boxes, scores[:2], STAMP)
    boxes[1, 2] = np.inf
    with pytest.raises(InvalidValue):
        boxes_to_marker_array(boxes, scores, STAMP)


# ---- stamps ------------------------------------------------------------------------------------------------------
def test_stamps():
    for ns in (0, 1, 999_999_999, 10**9, -1, STAMP, (2**31 - 1) * 10**9 + 999_999_999, -(2**31) * 10**9):
        t = ns_to_stamp(ns)
        assert 0 <= t.nanosec < 10**9 and stamp_to_ns(t) == ns
    assert (ns_to_stamp(-1).sec, ns_to_stamp(-1).nanosec) == (-1, 999_999_999)
    with pytest.raises(MessageFieldError, match="int32"):
        ns_to_stamp(2**31 * 10**9)


# ---- CameraInfo --------------------------------------------------------------------------------------------------
def test_camera_info_round_trip():
    K = np.array([[2183.375019, 0, 940.590363], [0, 2329.297332, 567.568513], [0, 0, 1]])
    D = np.array([-0.4801, 0.5012, -0.0011, 0.00032, 0.0])
    msg = cdr(camera_info_msg(K, D, 1920, 1080, STAMP, "infrastructure_camera"))
    assert msg.distortion_model == "plumb_bob" and msg.header.frame_id == "infrastructure_camera"
    assert stamp_to_ns(msg.header.stamp) == STAMP
    assert np.array_equal(np.reshape(msg.r, (3, 3)), np.eye(3))
    assert np.array_equal(np.reshape(msg.p, (3, 4)), np.hstack([K, np.zeros((3, 1))]))
    K2, D2, w, h = camera_info_arrays(msg)
    assert K2.tobytes() == K.tobytes() and D2.tobytes() == D.tobytes() and (w, h) == (1920, 1080)


def test_camera_info_errors():
    K = np.eye(3)
    with pytest.raises(MessageFieldError, match="plumb_bob"):
        camera_info_msg(K, np.zeros(4), 10, 10, 0, "c")
    with pytest.raises(MessageFieldError, match="K"):
        camera_info_msg(np.eye(4), np.zeros(5), 10, 10, 0, "c")
    with pytest.raises(MessageFieldError, match="uncalibrated"):
        camera_info_arrays(CameraInfo())
    bad = camera_info_msg(K, np.zeros(5), 10, 10, 0, "c")
    bad.k[4] = float("nan")
    with pytest.raises(MessageFieldError, match="finite"):
        camera_info_arrays(bad)


# ---- poses and quaternions ---------------------------------------------------------------------------------------
def rot(axis, angle):
    a = np.asarray(axis, float) / np.linalg.norm(axis)
    Kx = np.array([[0, -a[2], a[1]], [a[2], 0, -a[0]], [-a[1], a[0], 0]])
    return np.eye(3) + math.sin(angle) * Kx + (1 - math.cos(angle)) * Kx @ Kx


def test_quaternions_every_branch():
    rng = np.random.default_rng(3)
    Rs = [np.eye(3), rot([1, 0, 0], math.pi), rot([0, 1, 0], math.pi), rot([0, 0, 1], math.pi),
          rot([1, 1, 0], 3.1), *(rot(rng.normal(size=3), rng.uniform(0, math.pi)) for _ in range(20))]
    for R in Rs:
        q = rotation_to_quat(R)
        assert abs(np.linalg.norm(q) - 1) < 1e-15 and q[3] >= 0
        assert np.abs(quat_to_rotation(q) - R).max() < 1e-12
    q = rotation_to_quat(rot([0, 0, 1], 0.7))
    assert np.allclose(q, [0, 0, math.sin(0.35), math.cos(0.35)], atol=1e-15)


def test_pose_round_trip_float64():
    T = np.eye(4)
    T[:3, :3] = rot([0.2, -0.3, 1.0], 2.2)
    T[:3, 3] = [441234.123456789, 4427431.987654321, 37.100000001]
    msg = cdr(pose_msg(T, STAMP))
    assert msg.header.frame_id == "world" and stamp_to_ns(msg.header.stamp) == STAMP
    T2 = pose_to_T(msg)
    assert T2[:3, 3].tobytes() == T[:3, 3].tobytes()                         # bit-exact translation
    assert np.abs(T2[:3, :3] - T[:3, :3]).max() < 1e-12 and np.array_equal(T2[3], [0, 0, 0, 1])


def test_pose_orthonormalises_few_digit_rotations():
    T = np.eye(4)
    T[:3, :3] = np.round(rot([1, 2, 3], 1.0), 3)                             # as stored by some DAIR releases
    T2 = pose_to_T(cdr(pose_msg(T, 0)))
    R2 = T2[:3, :3]
    assert np.abs(R2 @ R2.T - np.eye(3)).max() < 1e-12 and abs(np.linalg.det(R2) - 1) < 1e-12
    assert np.abs(R2 - nearest_rotation(T[:3, :3])).max() < 1e-12
    assert np.abs(R2 - T[:3, :3]).max() < 2e-3


def test_pose_errors():
    with pytest.raises(MessageFieldError):
        pose_msg(np.full((4, 4), np.nan), 0)
    msg = PoseStamped()
    assert np.array_equal(pose_to_T(msg), np.eye(4))                         # ROS default: w = 1
    msg.pose.orientation.w = 0.0
    with pytest.raises(MessageFieldError, match="quaternion"):
        pose_to_T(msg)                                                       # all-zero quaternion
    msg.pose.orientation.w, msg.pose.position.y = 1.0, float("inf")
    with pytest.raises(MessageFieldError, match="position"):
        pose_to_T(msg)


# ---- diagnostics -------------------------------------------------------------------------------------------------
def test_diagnostics_round_trip():
    vals = {"latency_ms": 12.345678901234, "bytes": 32924, "mode": "fused"}
    msg = cdr(diagnostic_array(STAMP, "emiff_vehicle_node", Level.WARN, "infra feature stale", vals))
    assert isinstance(msg, DiagnosticArray) and stamp_to_ns(msg.header.stamp) == STAMP
    s = msg.status[0]
    assert s.level == b"\x01" and s.name == "emiff_vehicle_node" and s.message == "infra feature stale"
    got = diagnostic_values(msg)
    assert float(got["latency_ms"]) == vals["latency_ms"] and got["bytes"] == "32924" and got["mode"] == "fused"
    assert diagnostic_values(msg, "other") == {}
    with pytest.raises(InvalidValue):
        diagnostic_array(0, "n", 0, "", {"x": [1, 2]})
    with pytest.raises(ValueError):
        diagnostic_array(0, "n", 7, "", {})


def test_frame_diagnostics_read_back_typed():
    from msg_codec.diagnostics import VEHICLE_NODE, read_frame_diagnostics
    vals = {"decode_ms": 1.5, "model_ms": 812.25, "fused": 1, "reason": "fused (re-used feature)", "boxes": 3,
            "feature_stamp_ns": STAMP - 40_000_000, "feature_age_ms": 40.0, "feature_payload_bytes": 3840,
            "feature_frame_bytes": 4124, "frames_fused": 7, "io_s": 0.25}
    msg = cdr(diagnostic_array(STAMP, VEHICLE_NODE, Level.OK, "fused", vals))
    d = read_frame_diagnostics(msg, VEHICLE_NODE)
    assert (d.node, d.stamp_ns, d.level, d.message) == (VEHICLE_NODE, STAMP, Level.OK, "fused")
    assert d.fused and d.reason == "fused (re-used feature)" and d.boxes == 3
    assert (d.feature_stamp_ns, d.feature_age_ms) == (STAMP - 40_000_000, 40.0)
    assert (d.feature_payload_bytes, d.feature_frame_bytes, d.count("frames_fused")) == (3840, 4124, 7)
    assert d.timings_ms == {"decode_ms": 1.5, "model_ms": 812.25, "feature_age_ms": 40.0}
    assert d.count("not_there") == 0 and read_frame_diagnostics(msg, "emiff_infra_node") is None
    alone = read_frame_diagnostics(cdr(diagnostic_array(STAMP, VEHICLE_NODE, Level.WARN, "vehicle-only",
                                                        {"fused": 0, "feature_stamp_ns": -1})), VEHICLE_NODE)
    assert not alone.fused and alone.level == Level.WARN and alone.feature_payload_bytes == 0
    bad = read_frame_diagnostics(cdr(diagnostic_array(STAMP, VEHICLE_NODE, 0, "", {"boxes": "many"})), VEHICLE_NODE)
    with pytest.raises(InvalidValue, match="boxes='many'"):
        bad.boxes


def test_frame_status_writers_round_trip():
    """What the nodes write (VehicleFrameStatus / InfraFrameStatus) reads back typed, same keys and values."""
    from msg_codec.diagnostics import (INFRA_NODE, VEHICLE_NODE, InfraFrameStatus, VehicleFrameStatus,
                                       read_frame_diagnostics)
    counts = {"frames_fused": 2, "frames_vehicle_only": 1, "frames_failed": 0, "bad_features": 3}
    fused = VehicleFrameStatus(STAMP, {"decode_ms": 1.5, "model_ms": 80.25}, True, "fused", 12.5, 4, "interpolated",
                               10.0, STAMP - 40_000_000, 40.0, 3840, 4124, frames_dropped=5, queue_jobs=1,
                               frame_ms=95.0, io_s=0.5, compute_s=2.0, model_s=1.5, counts=counts)
    d = read_frame_diagnostics(cdr(fused.to_msg("vehicle_lidar")), VEHICLE_NODE)
    assert (d.stamp_ns, d.level, d.message, d.fused, d.reason) == (STAMP, Level.OK, "fused", True, "fused")
    assert (d.waited_ms, d.boxes, d.pose, d.pose_gap_ms, d.feature_stamp_ns, d.feature_age_ms) == (
        12.5, 4, "interpolated", 10.0, STAMP - 40_000_000, 40.0)
    assert (d.feature_payload_bytes, d.feature_frame_bytes, d.count("frames_dropped"), d.count("queue_jobs")) == (
        3840, 4124, 5, 1)
    assert {k: d.count(k) for k in counts} == counts and (d.number("io_s"), d.number("model_s")) == (0.5, 1.5)
    assert d.timings_ms == {"decode_ms": 1.5, "model_ms": 80.25, "waited_ms": 12.5, "pose_gap_ms": 10.0,
                            "feature_age_ms": 40.0, "frame_ms": 95.0} and d.error == ""
    only = read_frame_diagnostics(cdr(VehicleFrameStatus(
        STAMP, {}, False, "no feature", 300.0, 0, "exact", 0.0, -1, -1.0, 0, 0, 0, 0, 1.0, 0.0, 0.0, 0.0,
        counts).to_msg("")), VEHICLE_NODE)
    assert (only.level, only.message, only.fused, only.feature_stamp_ns) == (Level.WARN, "vehicle-only", False, -1)
    failed = read_frame_diagnostics(cdr(VehicleFrameStatus(
        STAMP, {}, False, "fused", 0.0, 0, "exact", 0.0, -1, -1.0, 0, 0, 0, 0, 1.0, 0.0, 0.0, 0.0, counts,
        error="ImageError: not a JPEG").to_msg("")), VEHICLE_NODE)
    assert (failed.level, failed.message, failed.error) == (Level.ERROR, "error", "ImageError: not a JPEG")
    infra = InfraFrameStatus(STAMP, {"model_ms": 30.0, "encode_ms": 1.25}, 3840, 4200, 76, 1, 9, 2, 33.0, 4.0, 3.0, 0.5)
    i = read_frame_diagnostics(cdr(infra.to_msg("infrastructure_camera")), INFRA_NODE)
    assert (i.level, i.message, i.payload_bytes, i.frame_bytes, i.signature_bytes) == (
        Level.OK, "feature sent", 3840, 4200, 76)
    assert (i.count("frames_failed"), i.count("seq"), i.count("skipped"), i.number("busy_s")) == (1, 9, 2, 4.0)
    assert i.timings_ms == {"model_ms": 30.0, "encode_ms": 1.25, "frame_ms": 33.0}
    assert read_frame_diagnostics(cdr(infra.to_msg("")), VEHICLE_NODE) is None
