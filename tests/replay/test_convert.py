"""`emiff convert`: the MCAP, read back with an INDEPENDENT decoder (mcap + mcap_ros2), equals the dataset."""
from __future__ import annotations

import json
import math
import subprocess
import sys
from collections import defaultdict
from pathlib import Path

import numpy as np
import pytest
from mcap.reader import make_reader
from mcap_ros2.decoder import DecoderFactory

from emiff_core.data import load_pairs
from ros_runtime.qos import parse_offered_qos
from emiff_cli.convert_cmd import main as convert_main
from replay import convert as conv
from tests.core.dair_fixture import write_dair_fixture

EMIFF = str(Path(sys.executable).with_name("emiff"))


@pytest.fixture(scope="module")
def dair(tmp_path_factory) -> Path:
    root = tmp_path_factory.mktemp("dair")
    write_dair_fixture(root)
    return root


def decode_all(path: Path) -> tuple[list, object, dict]:
    """(schema, channel, message, decoded) in file order, the summary and the metadata, CRCs validated."""
    with open(path, "rb") as f:
        reader = make_reader(f, validate_crcs=True, decoder_factories=[DecoderFactory()])
        header = reader.get_header()
        rows = list(reader.iter_decoded_messages(log_time_order=False))
        summary = reader.get_summary()
        meta = {m.name: dict(m.metadata) for m in reader.iter_metadata()}
    assert header.profile == "ros2"
    return rows, summary, meta


def stamp_ns(header) -> int:
    return header.stamp.sec * 1_000_000_000 + header.stamp.nanosec


def pose_T(msg) -> np.ndarray:
    """PoseStamped -> (4, 4) rigid T_world<-child, decoded here (not with the project's helpers)."""
    p, q = msg.pose.position, msg.pose.orientation
    assert msg.header.frame_id == "world"
    assert math.isclose(q.x ** 2 + q.y ** 2 + q.z ** 2 + q.w ** 2, 1.0, abs_tol=1e-12)
    T = np.eye(4)
    x, y, z, w = q.x, q.y, q.z, q.w
    T[:3, :3] = [[1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
                 [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
                 [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)]]
    T[:3, 3] = [p.x, p.y, p.z]
    return T


def check_pose(msg, T: np.ndarray) -> None:
    """A rigid pose (the vehicle LiDAR): translation bit-exact, rotation the nearest one."""
    got = pose_T(msg)
    np.testing.assert_array_equal(got[:3, 3], T[:3, 3])          # float64 end to end
    np.testing.assert_allclose(got[:3, :3], T[:3, :3], atol=1e-3)  # 4-digit rotations: within their rounding


def check_camera(info, pose, cam) -> np.ndarray:
    """CameraInfo r = S and pose = c' rebuild the affine camera: S·inv(pose) = inv(T_world_cam), to float64
    precision for a non-rigid camera; r = I where the calibration is rigid to 1e-5 (then within that).
    Returns S."""
    S = np.reshape(info.r, (3, 3))
    np.testing.assert_allclose(S, S.T, atol=1e-12)
    assert np.linalg.eigvalsh(S).min() > 0
    T_cam_world = np.linalg.inv(cam.T_world_cam)
    rebuilt = S @ np.linalg.inv(pose_T(pose))[:3]
    scale = np.abs(T_cam_world[:3]).max(axis=0)            # world columns: thousands of metres in t
    tol = 1e-5 if np.array_equal(S, np.eye(3)) else 1e-12
    np.testing.assert_allclose(rebuilt / scale, T_cam_world[:3] / scale, rtol=0, atol=tol)
    return S


def check_info(msg, cam, frame: str) -> None:
    assert msg.header.frame_id == frame
    np.testing.assert_array_equal(np.reshape(msg.k, (3, 3)), cam.K)
    np.testing.assert_array_equal(msg.d, cam.D)
    assert (msg.width, msg.height, msg.distortion_model) == (cam.width, cam.height, "plumb_bob")
    np.testing.assert_array_equal(np.reshape(msg.p, (3, 4)), np.hstack([cam.K, np.zeros((3, 1))]))


def check_gt(msg, boxes: np.ndarray) -> None:
    assert msg.markers[0].action == 3  # DELETEALL first (docs/architecture.md#topics-frames-and-stamps)
    cubes = msg.markers[1:]
    assert len(cubes) == len(boxes)
    for rank, (m, b) in enumerate(zip(cubes, boxes)):
        assert (m.ns, m.id, m.type, m.header.frame_id, float(m.text)) == ("car", rank, 1, "vehicle_lidar", 1.0)
        np.testing.assert_allclose([m.pose.position.x, m.pose.position.y, m.pose.position.z], b[:3], atol=1e-9)
        np.testing.assert_allclose([m.scale.x, m.scale.y, m.scale.z], b[3:6], atol=1e-9)
        yaw = 2 * math.atan2(m.pose.orientation.z, m.pose.orientation.w)
        assert math.isclose(math.remainder(yaw - b[6], 2 * math.pi), 0.0, abs_tol=1e-9)


def check_tf(tf_rows, pairs) -> None:
    """/tf: world -> vehicle_lidar at each vehicle stamp; /tf_static: the mounting and the roadside camera."""
    tf = [(m.log_time, msg) for _, c, m, msg in tf_rows if c.topic == "/tf"]
    assert [t for t, _ in tf] == [p.vehicle_stamp_us * 1000 for p in pairs]
    for (_, msg), pair in zip(tf, pairs):
        (t,) = msg.transforms
        assert (t.header.frame_id, t.child_frame_id) == ("world", "vehicle_lidar")
        tr = t.transform.translation
        np.testing.assert_array_equal([tr.x, tr.y, tr.z], pair.T_world_vehicle_lidar[:3, 3])
    last = {t.child_frame_id: t for _, c, _, msg in tf_rows if c.topic == "/tf_static" for t in msg.transforms}
    assert {(t.header.frame_id, c) for c, t in last.items()} == {("vehicle_lidar", "vehicle_camera"),
                                                                  ("world", "infrastructure_camera")}
    p = pairs[-1]
    M = np.linalg.inv(p.T_world_vehicle_lidar) @ p.vehicle_cam.T_world_cam   # the mounting, approximately (rigid parts)
    np.testing.assert_allclose([last["vehicle_camera"].transform.translation.x], [M[0, 3]], atol=1e-3)


@pytest.fixture(scope="module")
def synthetic(tmp_path_factory) -> Path:
    """2 pairs from the synthetic generator, small images."""
    root = tmp_path_factory.mktemp("syn") / "dair"
    subprocess.run([EMIFF, "sample", str(root), "--pairs", "2", "--seed", "5", "--image-size", "320x180",
                    "--workers", "1"], check=True, capture_output=True, timeout=300)
    return root


@pytest.fixture(scope="module")
def synthetic_release(tmp_path_factory) -> Path:
    """3 pairs in the released files' forms (non-rigid infrastructure camera, a repeated vehicle frame)."""
    root = tmp_path_factory.mktemp("syn_release") / "dair"
    subprocess.run([EMIFF, "sample", str(root), "--pairs", "3", "--seed", "5", "--image-size", "320x180",
                    "--frames-per-scene", "3", "--workers", "1", "--release-quirks"],
                   check=True, capture_output=True, timeout=300)
    return root


@pytest.mark.parametrize("source", ["dair", "synthetic", "synthetic_release"])
def test_mcap_decodes_independently_to_the_dataset(source, request, tmp_path, capsys):
    root = request.getfixturevalue(source)
    out = tmp_path / "pairs.mcap"
    assert convert_main([str(root), str(out), "--no-progress"]) == 0
    printed = capsys.readouterr().out
    pairs = load_pairs(root)
    assert f"{conv.VEHICLE_IMAGE:<42} {len(pairs):>7} msgs" in printed
    assert sum(len(p.gt_boxes) for p in pairs) > 0
    rows, summary, meta = decode_all(out)
    assert {s.encoding for s in summary.schemas.values()} == {"ros2msg"}
    assert {c.message_encoding for c in summary.channels.values()} == {"cdr"}
    assert {c.compression for c in summary.chunk_indexes} == {"zstd"}
    tf = {"/tf": conv.TF_TYPE, "/tf_static": conv.TF_TYPE}
    assert {c.topic: summary.schemas[c.schema_id].name for c in summary.channels.values()} == {**conv.TOPIC_TYPES, **tf}
    tf_rows = [r for r in rows if r[1].topic in tf]
    rows = [r for r in rows if r[1].topic not in tf]
    assert len(rows) == 8 * len(pairs)
    check_tf(tf_rows, pairs)
    for c in summary.channels.values():   # each channel: the QoS a replay offers, in rosbag2's form
        (q,) = parse_offered_qos(c.metadata["offered_qos_profiles"])
        want = ("TRANSIENT_LOCAL", 1) if c.topic == "/tf_static" else ("VOLATILE", 100 if c.topic == "/tf" else 10)
        assert (q.reliability.name, q.durability.name, q.depth) == ("RELIABLE", *want), c.topic

    by_pair = defaultdict(dict)  # pair index -> topic -> decoded
    for schema, channel, message, msg in rows:
        assert message.log_time == message.publish_time == stamp_ns(
            msg.header if hasattr(msg, "header") else msg.markers[0].header)
        by_pair[message.sequence][channel.topic] = (message.log_time, msg)
    # file order: pair by pair in data_info order, each pair sorted by log time
    seqs = [m.sequence for _, _, m, _ in rows]
    assert seqs == sorted(seqs)
    for k in range(len(pairs)):
        times = [m.log_time for _, _, m, _ in rows if m.sequence == k]
        assert times == sorted(times)

    for k, pair in enumerate(pairs):
        got = by_pair[k]
        v_ns, i_ns = pair.vehicle_stamp_us * 1000, pair.infra_stamp_us * 1000
        for topic in (conv.VEHICLE_IMAGE, conv.VEHICLE_INFO, conv.VEHICLE_CAM_POSE, conv.VEHICLE_POSE, conv.GT_BOXES):
            assert got[topic][0] == v_ns
        for topic in (conv.INFRA_IMAGE, conv.INFRA_INFO, conv.INFRA_CAM_POSE):
            assert got[topic][0] == i_ns
        for topic, path, frame in ((conv.VEHICLE_IMAGE, pair.vehicle_image, "vehicle_camera"),
                                   (conv.INFRA_IMAGE, pair.infra_image, "infrastructure_camera")):
            img = got[topic][1]
            assert (img.format, img.header.frame_id) == ("jpeg", frame)
            assert bytes(img.data) == Path(path).read_bytes()
        check_info(got[conv.VEHICLE_INFO][1], pair.vehicle_cam, "vehicle_camera")
        check_info(got[conv.INFRA_INFO][1], pair.infra_cam, "infrastructure_camera")
        S_v = check_camera(got[conv.VEHICLE_INFO][1], got[conv.VEHICLE_CAM_POSE][1], pair.vehicle_cam)
        S_i = check_camera(got[conv.INFRA_INFO][1], got[conv.INFRA_CAM_POSE][1], pair.infra_cam)
        if source == "synthetic":     # rigid calibrations: r is the identity and c' is the camera itself
            for S, cam, topic in ((S_v, pair.vehicle_cam, conv.VEHICLE_CAM_POSE),
                                  (S_i, pair.infra_cam, conv.INFRA_CAM_POSE)):
                np.testing.assert_array_equal(S, np.eye(3))
                np.testing.assert_allclose(pose_T(got[topic][1]), cam.T_world_cam, rtol=0, atol=1e-6)
        check_pose(got[conv.VEHICLE_POSE][1], pair.T_world_vehicle_lidar)
        check_gt(got[conv.GT_BOXES][1], pair.gt_boxes)

    rows_meta = json.loads(meta[conv.METADATA_PAIRS]["pairs"])
    assert rows_meta == [[p.vehicle_stamp_us * 1000, p.vehicle_id, p.infra_id, p.infra_stamp_us * 1000] for p in pairs]
    assert meta[conv.METADATA_CONVERT]["split"] == "all"


def test_split_limit_and_async_are_applied(dair, tmp_path):
    out = tmp_path / "a.mcap"
    assert convert_main([str(dair), str(out), "--async-k", "1", "--limit", "1", "--no-progress"]) == 0
    pair = load_pairs(dair, async_k=1, limit=1)[0]
    rows, _, meta = decode_all(out)
    assert len([r for r in rows if not r[1].topic.startswith("/tf")]) == 8
    assert json.loads(meta[conv.METADATA_PAIRS]["pairs"])[0][1:3] == [pair.vehicle_id, pair.infra_id]
    img = next(msg for _, c, _, msg in rows if c.topic == conv.INFRA_IMAGE)
    assert bytes(img.data) == Path(pair.infra_image).read_bytes()
    assert meta[conv.METADATA_CONVERT]["async_k"] == "1"

    out2 = tmp_path / "val.mcap"
    assert convert_main([str(dair), str(out2), "--split", "val", "--no-progress"]) == 0
    ids = [r[1] for r in json.loads(decode_all(out2)[2][conv.METADATA_PAIRS]["pairs"])]
    assert ids == [p.vehicle_id for p in load_pairs(dair, split="val")]


@pytest.mark.parametrize("exc", [RuntimeError("disk on fire"), KeyboardInterrupt()])
def test_failure_mid_conversion_leaves_no_file(dair, tmp_path, monkeypatch, exc):
    calls = []
    real = conv.pair_messages

    def failing(pair):
        calls.append(pair)
        if len(calls) == 2:
            raise exc
        return real(pair)
    monkeypatch.setattr(conv, "pair_messages", failing)
    out = tmp_path / "x.mcap"
    if isinstance(exc, KeyboardInterrupt):
        assert convert_main([str(dair), str(out), "--no-progress"]) == 130
    else:
        with pytest.raises(RuntimeError, match="disk on fire"):
            conv.convert(dair, out, progress=False)
    assert len(calls) == 2
    assert list(tmp_path.iterdir()) == []  # neither x.mcap nor x.mcap.partial


def test_reader_errors_are_one_line_exit_2(tmp_path, capsys):
    assert convert_main([str(tmp_path / "nowhere"), str(tmp_path / "o.mcap"), "--no-progress"]) == 2
    err = capsys.readouterr().err.strip()
    assert err.startswith("emiff convert:") and len(err.splitlines()) == 1 and "nowhere" in err
    assert not (tmp_path / "o.mcap").exists()


def test_pairs_metadata_round_trip_and_bad_rows():
    """replay/pairs_meta.py: the one writer and reader of the emiff.pairs record."""
    from replay.mcap_io import McapIOError
    from replay.pairs_meta import PairRow, decode_pairs, encode_pairs
    rows = [PairRow(1_626_247_179_676_000_000, "015438", "000084", 1_626_247_179_640_000_000),
            PairRow(1_626_247_179_776_000_000, "015439", "000085", 1_626_247_179_740_000_000)]
    meta = encode_pairs(rows)
    assert meta["columns"] == "vehicle_stamp_ns,vehicle_id,infra_id,infra_stamp_ns" and meta["count"] == "2"
    assert json.loads(meta["pairs"])[0] == [1_626_247_179_676_000_000, "015438", "000084", 1_626_247_179_640_000_000]
    assert decode_pairs(meta, "x.mcap") == rows
    for bad in ({}, {"pairs": "not json"}, {"pairs": "[[1, 2]]"}, {"pairs": '[["a", "b", "c", "d"]]'}):
        with pytest.raises(McapIOError, match="x.mcap: metadata emiff.pairs is malformed"):
            decode_pairs(bad, "x.mcap")


def _raw_T(obj: dict) -> np.ndarray:
    """(4,4) of a released {rotation, translation} as written (strings allowed), no orthonormalisation."""
    T = np.eye(4)
    T[:3, :3] = np.array(obj["rotation"], dtype=float)
    T[:3, 3] = np.array(obj["translation"], dtype=float).reshape(3)
    return T


def _raw_delta(v2w: dict, coop_entry: dict) -> np.ndarray:
    src = v2w.get("relative_error", coop_entry["system_error_offset"])
    return np.zeros(2) if src == "" else np.array([float(src[k] or 0) for k in ("delta_x", "delta_y")])


def _raw_world_to_pixels(root: Path, vid: str, iid: str, coop_entry: dict) -> dict[str, np.ndarray]:
    """The released projections world -> pixels, P (3, 4) per camera, from the raw JSON files only."""
    rd = lambda side, kind, fid: json.loads((root / side / "calib" / kind / f"{fid}.json").read_text())  # noqa: E731
    v, i = "vehicle-side", "infrastructure-side"
    l2n = rd(v, "lidar_to_novatel", vid)
    T_world_lidar = _raw_T(rd(v, "novatel_to_world", vid)) @ _raw_T(l2n.get("transform", l2n))
    K_v = np.array(rd(v, "camera_intrinsic", vid)["cam_K"], dtype=float).reshape(3, 3)
    P_v = K_v @ (_raw_T(rd(v, "lidar_to_camera", vid)) @ np.linalg.inv(T_world_lidar))[:3]
    v2w = rd(i, "virtuallidar_to_world", iid)
    T_world_vlidar = _raw_T(v2w)
    T_world_vlidar[:2, 3] += _raw_delta(v2w, coop_entry)
    K_i = np.array(rd(i, "camera_intrinsic", iid)["cam_K"], dtype=float).reshape(3, 3)
    P_i = K_i @ (_raw_T(rd(i, "virtuallidar_to_camera", iid)) @ np.linalg.inv(T_world_vlidar))[:3]
    return {"vehicle": P_v, "infrastructure": P_i}


@pytest.mark.parametrize("source", ["dair", "synthetic_release"])
def test_gt_corners_project_from_the_mcap_alone_as_with_the_released_matrices(source, request, tmp_path):
    """Pixels of every label_world corner from the MCAP's camera_info (k, r) and camera pose, decoded with
    mcap_ros2, equal the released projection P (raw JSON matrices) within 0.5 px; a camera is non-rigid."""
    dair = request.getfixturevalue(source)
    out = tmp_path / "pairs.mcap"
    assert convert_main([str(dair), str(out), "--no-progress"]) == 0
    rows, _, meta = decode_all(out)
    by_pair = defaultdict(dict)
    for _, channel, message, msg in rows:
        by_pair[message.sequence][channel.topic] = msg
    coop = {e["vehicle_image_path"][-10:-4] + e["infrastructure_image_path"][-10:-4]: e
            for e in json.loads((dair / "cooperative/data_info.json").read_text())}
    worst, compared, dets = 0.0, 0, []
    for k, (_, vid, iid, _) in enumerate(json.loads(meta[conv.METADATA_PAIRS]["pairs"])):
        labels = json.loads((dair / f"cooperative/label_world/{vid}.json").read_text())
        X = np.array([o["world_8_points"] for o in labels
                      if all(float(o["3d_dimensions"][d]) > 0 for d in "lwh")], dtype=float).reshape(-1, 3)
        Xh = np.hstack([X, np.ones((len(X), 1))]).T                                   # (4, N) world
        raw = _raw_world_to_pixels(dair, vid, iid, coop[vid + iid])
        for side, info_t, pose_t in (("vehicle", conv.VEHICLE_INFO, conv.VEHICLE_CAM_POSE),
                                     ("infrastructure", conv.INFRA_INFO, conv.INFRA_CAM_POSE)):
            info, pose = by_pair[k][info_t], by_pair[k][pose_t]
            K, S = np.reshape(info.k, (3, 3)), np.reshape(info.r, (3, 3))
            dets.append(np.linalg.det(S))
            uvw = K @ S @ (np.linalg.inv(pose_T(pose)) @ Xh)[:3]                       # (3, N)
            want = raw[side] @ Xh
            front = want[2] > 0.1
            err = np.abs(uvw[:2, front] / uvw[2, front] - want[:2, front] / want[2, front])
            worst, compared = max(worst, float(err.max(initial=0.0))), compared + int(front.sum())
    assert compared >= 16
    print(f"worst {worst:.3g} px over {compared} corners")
    assert worst < 0.5, worst
    assert min(dets) == pytest.approx(0.81, abs=2e-3)      # the non-rigid infrastructure camera travelled as S
