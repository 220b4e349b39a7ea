"""The plain parts of deployment (no ROS process): offered-QoS text, TF CDR, pose lookup, frame assembly,
pose resampling and parameter checks."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.qos import DurabilityPolicy, ReliabilityPolicy

from emiff_core.geometry.transforms import make_T
from emiff_vehicle_node.assemble import FrameAssembler
from ros_runtime import qos
from ros_runtime.params import Param, ParamError, at_least, coerce
from msg_codec.pose_buffer import PoseBuffer, interpolate
from replay.synthetic.scene import euler

MS = 1_000_000


def _T(yaw: float, x: float, y: float = 1700.25) -> np.ndarray:
    return make_T(euler(yaw, 0.0, 0.0), [x, y, 19.5])


def test_offered_qos_text_round_trips_and_reads_humble_numbers():
    text = qos.offered_qos_text([qos.FEATURE, qos.SENSOR_DATA])
    assert text.startswith("- history: keep_last\n  depth: 10\n  reliability: reliable\n  durability: transient_local")
    back = qos.parse_offered_qos(text)
    assert [(q.reliability, q.durability, q.depth) for q in back] == [
        (ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 10),
        (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.VOLATILE, 5)]
    humble = r'"- history: 3\n  depth: 0\n  reliability: 2\n  durability: 1\n  deadline:\n    sec: 9223372036\n    nsec: 1"'
    (h,) = qos.parse_offered_qos(humble)      # rosbag2 (Humble) numbers: 2 = best effort, 1 = transient local
    assert (h.reliability, h.durability) == (ReliabilityPolicy.BEST_EFFORT, DurabilityPolicy.TRANSIENT_LOCAL)
    with pytest.raises(qos.QosTextError, match="reliability 'sometimes'"):
        qos.parse_offered_qos("- reliability: sometimes")


def test_replay_qos_matches_every_recorded_reader():
    mixed = qos.replay_qos([qos.SENSOR_DATA, qos.FEATURE])
    assert (mixed.reliability, mixed.durability, mixed.depth) == (
        ReliabilityPolicy.RELIABLE, DurabilityPolicy.TRANSIENT_LOCAL, 10)
    assert qos.replay_qos([qos.SENSOR_DATA]).reliability == ReliabilityPolicy.BEST_EFFORT
    assert qos.replay_qos([]) is qos.REPLAY_PUB


def test_tf_cdr_decodes_with_rclpy_and_mcap_ros2():
    import io
    from geometry_msgs.msg import TransformStamped
    from mcap.reader import make_reader
    from mcap.writer import Writer
    from mcap_ros2.decoder import DecoderFactory
    from rclpy.serialization import deserialize_message
    from msg_codec.schema import schema_text
    from msg_codec.tf import TF_TYPE, Transform, tf_message_cdr, transform_stamped_cdr
    T = _T(0.3, 2641.987654321)
    t = Transform("world", "vehicle_lidar", 1_626_000_000_123_456_789, T)
    one = deserialize_message(transform_stamped_cdr(t), TransformStamped)
    assert (one.header.frame_id, one.child_frame_id, one.header.stamp.nanosec) == ("world", "vehicle_lidar", 123_456_789)
    assert one.transform.translation.x == T[0, 3]
    buf = io.BytesIO()
    w = Writer(buf)
    w.start(profile="ros2")
    sid = w.register_schema(name=TF_TYPE, encoding="ros2msg", data=schema_text(TF_TYPE).encode())
    cid = w.register_channel(topic="/tf", message_encoding="cdr", schema_id=sid)
    w.add_message(cid, log_time=1, publish_time=1, data=tf_message_cdr([t, Transform("a", "bcd", 7, np.eye(4))]))
    w.finish()
    buf.seek(0)
    (_, _, _, msg), = make_reader(buf, decoder_factories=[DecoderFactory()]).iter_decoded_messages()
    a, b = msg.transforms
    assert (a.child_frame_id, b.header.frame_id, b.child_frame_id, b.header.stamp.nanosec) == ("vehicle_lidar", "a", "bcd", 7)
    q = a.transform.rotation
    np.testing.assert_allclose([q.x, q.y, q.z, q.w], [one.transform.rotation.x, one.transform.rotation.y,
                                                      one.transform.rotation.z, one.transform.rotation.w])
    assert b.transform.rotation.w == 1.0


def test_pose_buffer_exact_interpolated_wait_gap_and_too_old():
    buf = PoseBuffer(capacity=3, max_gap_ns=50 * MS)
    T0, T1 = _T(0.0, 2600.0), _T(0.2, 2601.0)
    buf.add(100 * MS, T1)
    buf.add(90 * MS, T0)                                   # out of order is fine
    exact = buf.lookup(90 * MS)
    assert exact.status == "exact" and np.array_equal(exact.T, T0)
    mid = buf.lookup(95 * MS)
    assert mid.status == "interpolated" and mid.gap_ns == 10 * MS
    np.testing.assert_allclose(mid.T, interpolate(T0, T1, 0.5))
    assert np.isclose(mid.T[0, 3], 2600.5) and np.isclose(np.arctan2(mid.T[1, 0], mid.T[0, 0]), 0.1)
    assert buf.lookup(101 * MS).status == "wait"
    buf.add(200 * MS, T1)
    assert buf.lookup(150 * MS).status == "gap"
    buf.add(210 * MS, T1)                                  # capacity 3: the 90 ms pose falls out
    assert buf.lookup(95 * MS).status == "too_old"


def test_frame_assembler_uses_latest_info_mounting_and_skips_with_a_reason():
    fa = FrameAssembler(pose_capacity=10, max_pose_gap_ms=20.0, pose_wait_ms=100.0)
    M = make_T(euler(-1.5, 0.0, -1.5), [1.2, 0.1, -0.3])          # T_vehicle_lidar<-camera
    K = np.diag([1000.0, 1000.0, 1.0])
    fa.set_info(K)
    for k in range(4):                                             # 100 Hz, 3 ms before the image grid
        fa.add_pose((97 + 10 * k) * MS, _T(0.01 * k, 2600.0 + 0.1 * k))
    fa.add_camera_pose(107 * MS, _T(0.01, 2600.1) @ M)             # one camera pose, at a pose's own stamp
    fa.add_image(110 * MS, b"jpeg", now_ns=0)
    (f,), skipped = fa.ready(now_ns=1)
    assert skipped == [] and f.pose_status == "interpolated" and f.stamp_ns == 110 * MS
    np.testing.assert_allclose(np.linalg.inv(f.T_world_vehicle_lidar) @ f.T_world_camera, M, atol=1e-9)
    fa.add_image(200 * MS, b"late", now_ns=0)                      # no pose after 200 ms yet: waits, then gives up
    assert fa.ready(now_ns=50 * MS) == ([], [])
    _, (s,) = fa.ready(now_ns=100 * MS)
    assert s.stamp_ns == 200 * MS and "no a vehicle pose at or after the image stamp" in s.reason
    fa.add_pose(400 * MS, _T(0.0, 2601.0))
    fa.add_image(300 * MS, b"gap", now_ns=0)                       # neighbours 127 and 400 ms: a dropout
    _, (s,) = fa.ready(now_ns=0)
    assert "more than max_pose_gap_ms 20" in s.reason


def test_resampled_poses_give_back_the_recorded_pose_at_the_image_stamps():
    from rclpy.serialization import serialize_message
    from msg_codec.camera import pose_msg, pose_to_T
    from replay.pose_resample import resample
    stamps = [1_000 * MS + 100 * MS * k for k in range(6)]
    poses = [_T(0.02 * k, 2600.0 + 1.0 * k) for k in range(6)]       # constant velocity and turn rate
    out = resample([(s, serialize_message(pose_msg(T, s))) for s, T in zip(stamps, poses)], 100.0, 7.0)
    got = [o.stamp_ns for o in out]
    assert got[0] == stamps[0] - 3 * MS and all(b - a == 10 * MS for a, b in zip(got, got[1:]))
    assert got[-1] <= stamps[-1] + 10 * MS and not set(got) & set(stamps)   # never the image stamps
    from geometry_msgs.msg import PoseStamped
    from rclpy.serialization import deserialize_message
    buf = PoseBuffer(capacity=100, max_gap_ns=20 * MS)
    for o in out:
        buf.add(o.stamp_ns, pose_to_T(deserialize_message(o.data, PoseStamped)))
    for s, T in zip(stamps, poses):
        found = buf.lookup(s)
        assert found.status == "interpolated"
        np.testing.assert_allclose(found.T, pose_to_T(pose_msg(T, s)), atol=1e-6)


def test_parameters_take_an_int_for_a_float_and_reject_the_rest_in_one_line():
    spec = Param("max_age_ms", 200.0, "", at_least(0.0))
    assert coerce(spec, 200) == 200.0 and isinstance(coerce(spec, 200), float)
    for bad, want in (("abc", "'abc' (str): expected a number"), (True, "True (bool): expected a number"),
                      (-1.0, "-1.0: expected a number >= 0")):
        with pytest.raises(ParamError, match="^parameter max_age_ms: " + want.replace("(", r"\(").replace(")", r"\)")):
            coerce(spec, bad)
    with pytest.raises(ParamError, match="expected an integer"):
        coerce(Param("threads", 0, ""), 1.5)
    with pytest.raises(ParamError, match="expected one of best_effort, reliable"):
        coerce(Param("sensor_qos", "best_effort", "", choices=("best_effort", "reliable")), "fast")
