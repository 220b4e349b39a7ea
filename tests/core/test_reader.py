"""The DAIR-V2X-C reader against a hand-made folder whose poses are known (tests/core/dair_fixture.py)."""
from __future__ import annotations

import hashlib
import json
import logging
import pickle
import re
import shutil
from pathlib import Path

import numpy as np
import pytest

from emiff_core.data import BUNDLED_SPLIT_FILE, DatasetError, jpeg_size, load_pairs
from tests.core.dair_fixture import (DUPLICATE_PAIR, INFRA_SIZE, NON_RIGID, PAIRS, VEHICLE_SIZE,
                                     write_dair_fixture)


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("dair")
    return root, write_dair_fixture(root)


def _T(R, t) -> np.ndarray:
    """The matrices exactly as written (no orthonormalisation: calibration is used as released)."""
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = np.asarray(R), t
    return T


def _hand_poses(truth, vid: str, iid: str):
    """T_world_vlidar, T_world_vcam, T'_world_ivlidar, T_world_icam from the written values (docs/architecture.md#frames-and-calibration)."""
    T_vw = _T(*truth.novatel_to_world[vid]) @ _T(*truth.lidar_to_novatel[vid])
    T_world_vcam = T_vw @ np.linalg.inv(_T(*truth.lidar_to_camera[vid]))
    T_iw = _T(*truth.virtuallidar_to_world[iid])
    T_iw[:2, 3] += truth.delta[iid]
    T_world_icam = T_iw @ np.linalg.inv(_T(*truth.virtuallidar_to_camera[iid]))
    return T_vw, T_world_vcam, T_iw, T_world_icam


def _tree_digest(root: Path) -> dict[str, str]:
    return {str(p.relative_to(root)): hashlib.sha256(p.read_bytes()).hexdigest()
            for p in sorted(root.rglob("*")) if p.is_file()}


def test_pairs_in_data_info_order_with_ids_stamps_and_sizes(fixture_dir):
    root, truth = fixture_dir
    pairs = load_pairs(root)
    assert [(p.vehicle_id, p.infra_id) for p in pairs] == PAIRS
    for p in pairs:
        assert p.vehicle_image == (root / f"vehicle-side/image/{p.vehicle_id}.jpg").absolute()
        assert p.infra_image == (root / f"infrastructure-side/image/{p.infra_id}.jpg").absolute()
        assert p.vehicle_stamp_us == truth.vehicle_stamp_us[p.vehicle_id]
        assert p.infra_stamp_us == truth.infra_stamp_us[p.infra_id]
        assert (p.vehicle_cam.width, p.vehicle_cam.height) == VEHICLE_SIZE     # from the JPEG header
        assert (p.infra_cam.width, p.infra_cam.height) == INFRA_SIZE           # header or intrinsic json
        np.testing.assert_array_equal(p.vehicle_cam.K, truth.K_v[p.vehicle_id])
        np.testing.assert_array_equal(p.infra_cam.K, truth.K_i[p.infra_id])
        assert p.time_diff_ms == 0.0


def test_poses_equal_the_hand_chain(fixture_dir):
    root, truth = fixture_dir
    for p in load_pairs(root):
        T_vw, T_world_vcam, T_iw, T_world_icam = _hand_poses(truth, p.vehicle_id, p.infra_id)
        np.testing.assert_allclose(p.T_world_vehicle_lidar, T_vw, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.vehicle_cam.T_world_cam, T_world_vcam, rtol=0, atol=1e-9)
        np.testing.assert_allclose(p.infra_cam.T_world_cam, T_world_icam, rtol=0, atol=1e-9)
        # E_v = lidar_to_camera; E_i = virtuallidar_to_camera ∘ T'_iw⁻¹ ∘ T_vw (docs/architecture.md#frames-and-calibration)
        np.testing.assert_allclose(p.E_v, _T(*truth.lidar_to_camera[p.vehicle_id]), atol=1e-9)
        E_i = _T(*truth.virtuallidar_to_camera[p.infra_id]) @ np.linalg.inv(T_iw) @ T_vw
        np.testing.assert_allclose(p.E_i, E_i, atol=1e-8)
        for T in (p.T_world_vehicle_lidar, p.vehicle_cam.T_world_cam, p.infra_cam.T_world_cam):
            assert T.dtype == np.float64
        # kept as written: the 4-digit rotations are not orthonormal, the non-rigid camera stays non-rigid
        A = p.E_i[:3, :3]
        det, dev = np.linalg.det(A), np.abs(A @ A.T - np.eye(3)).max()
        if p.infra_id in NON_RIGID:
            assert det == pytest.approx(0.81, abs=1e-3) and dev > 0.2
        else:
            assert det == pytest.approx(1.0, abs=1e-3) and 0 < dev < 1e-3


def test_a_point_projected_with_P_i_follows_the_hand_chain(fixture_dir):
    root, truth = fixture_dir
    X = np.array([[20.0, 3.0, -1.0, 1.0], [45.0, -8.0, 0.5, 1.0]]).T        # (4, N) vehicle_lidar
    for p in load_pairs(root):
        T_vw, _, T_iw, _ = _hand_poses(truth, p.vehicle_id, p.infra_id)
        R_ic, t_ic = truth.virtuallidar_to_camera[p.infra_id]
        Rt = np.hstack([np.asarray(R_ic), np.asarray(t_ic)[:, None]])                    # (3, 4) as written
        hand = truth.K_i[p.infra_id] @ Rt @ np.linalg.inv(T_iw) @ T_vw @ X      # (3, N)
        got = p.P_i @ X
        np.testing.assert_allclose(got[:2] / got[2], hand[:2] / hand[2], atol=1e-6)   # pixels
        R_lc, t_lc = truth.lidar_to_camera[p.vehicle_id]
        hand_v = truth.K_v[p.vehicle_id] @ np.hstack([np.asarray(R_lc), np.asarray(t_lc)[:, None]]) @ X
        got_v = p.P_v @ X
        np.testing.assert_allclose(got_v[:2] / got_v[2], hand_v[:2] / hand_v[2], atol=1e-6)
        assert p.P_i.shape == p.P_v.shape == (3, 4)


def test_system_error_offset_source(fixture_dir):
    root, _ = fixture_dir
    offsets = {p.infra_id: p.system_error_offset for p in load_pairs(root)}
    # 000205: relative_error (1.25, -0.75) with the pair's offset ""; 000100: relative_error ("0.5", "")
    # wins over the pair's (9, 9); 000101: no relative_error -> the pair's system_error_offset, int 0 and a float
    assert offsets == {"000205": (1.25, -0.75), "000100": (0.5, 0.0), "000101": (0.0, 0.6600000000000001)}


def test_ground_truth_superclass_and_round_trip(fixture_dir):
    root, truth = fixture_dir
    for p in load_pairs(root):
        assert p.gt_types == truth.types[p.vehicle_id]           # Pedestrian, Cyclist, zero-size TRUCK dropped
        assert p.gt_boxes.shape == (len(p.gt_types), 7) and p.gt_corners_world.shape == (len(p.gt_types), 8, 3)
        np.testing.assert_allclose(p.gt_corners_world, truth.corners_world[p.vehicle_id], atol=1e-12)
        want = truth.boxes[p.vehicle_id]
        np.testing.assert_allclose(p.gt_boxes[:, :6], want[:, :6], atol=1e-6)
        dyaw = (p.gt_boxes[:, 6] - want[:, 6] + np.pi) % (2 * np.pi) - np.pi
        np.testing.assert_allclose(dyaw, 0.0, atol=1e-6)
    assert sum(len(p.gt_types) for p in load_pairs(root)) == 3


def test_split_selection_keeps_data_info_order(fixture_dir, tmp_path):
    root, _ = fixture_dir
    # ROOT/cooperative-split-data.json lists train sorted; data_info has 000012 before 000010
    assert [p.vehicle_id for p in load_pairs(root, "train")] == ["000012", "000010"]
    assert [p.vehicle_id for p in load_pairs(root, "val")] == ["000011"]
    assert load_pairs(root, "test") == []
    explicit = tmp_path / "split.json"
    explicit.write_text(json.dumps({"cooperative_split": {"train": ["000011", "000012"], "val": []}}))
    assert [p.vehicle_id for p in load_pairs(root, "train", split_file=explicit)] == ["000012", "000011"]
    with pytest.raises(DatasetError, match=r"split\.json: cooperative_split\.nope: expected one of"):
        load_pairs(root, "nope", split_file=explicit)


def test_bundled_official_split_when_the_root_has_none(tmp_path):
    write_dair_fixture(tmp_path, with_split_file=False)
    official = json.loads(BUNDLED_SPLIT_FILE.read_text())["cooperative_split"]
    assert [len(official[k]) for k in ("train", "val", "test")] == [4813, 1783, 2688]     # docs/architecture.md#the-dair-v2x-c-folder
    for split in ("train", "val", "test"):
        want = [v for v, _ in PAIRS if v in set(official[split])]
        assert [p.vehicle_id for p in load_pairs(tmp_path, split)] == want


def test_vic_async_k(fixture_dir):
    root, truth = fixture_dir
    # k=1: 000205 -> 000204 (in range 200-210); 000100 -> 000099 exists but is before batch start 100 (dropped);
    # 000101 -> 000100
    one = load_pairs(root, async_k=1)
    assert [(p.vehicle_id, p.infra_id) for p in one] == [("000012", "000204"), ("000011", "000100")]
    assert [p.time_diff_ms for p in one] == [pytest.approx(99.96), pytest.approx(100.0)]
    by_v = {p.vehicle_id: p for p in one}
    # the earlier frame's own calibration, relative_error ("" -> 0), image and stamp
    assert by_v["000012"].system_error_offset == (0.0, 0.0)
    assert by_v["000011"].system_error_offset == (0.5, 0.0)
    for p in one:
        _, _, _, T_world_icam = _hand_poses(truth, p.vehicle_id, p.infra_id)
        np.testing.assert_allclose(p.infra_cam.T_world_cam, T_world_icam, atol=1e-9)
        assert p.infra_stamp_us == truth.infra_stamp_us[p.infra_id]
        assert p.infra_image.name == f"{p.infra_id}.jpg"
        np.testing.assert_array_equal(p.gt_boxes, {q.vehicle_id: q for q in load_pairs(root)}[p.vehicle_id].gt_boxes)
    # k=2: 000203 is not in the infra data_info (dropped); 000098 and 000099 are before batch start 100
    assert load_pairs(root, async_k=2) == []
    # k=105: 000205 -> 000100 exists and is inside 000205's flat range 000000-000300, but the valid range
    # holding 000205 is 200-210 (not 0-50): valid_batch_splits wins over the flat ids, so the pair is dropped
    assert load_pairs(root, async_k=105) == []


def test_limit_and_argument_checks(fixture_dir):
    root, _ = fixture_dir
    assert [p.vehicle_id for p in load_pairs(root, limit=2)] == ["000012", "000010"]
    assert [p.vehicle_id for p in load_pairs(root, async_k=1, limit=1)] == ["000012"]
    assert load_pairs(root, limit=0) == []
    with pytest.raises(ValueError, match="async_k"):
        load_pairs(root, async_k=-1)


def _set(path: Path, edit) -> None:
    obj = json.loads(path.read_text())
    edit(obj)
    path.write_text(json.dumps(obj))


_BREAKS = {  # name -> (relative file, how to break it, the field the message must name, expected text)
    "missing file": ("vehicle-side/calib/lidar_to_camera/000010.json", lambda p: p.unlink(),
                     "(file)", "expected an existing file"),
    "bad json": ("infrastructure-side/calib/virtuallidar_to_world/000101.json",
                 lambda p: p.write_text(p.read_text()[:-7]), "(json)", "expected valid JSON"),
    "missing key": ("vehicle-side/calib/novatel_to_world/000011.json",
                    lambda p: _set(p, lambda o: o.pop("rotation")), "rotation", "expected the key"),
    "wrong shape": ("vehicle-side/calib/lidar_to_camera/000010.json",
                    lambda p: _set(p, lambda o: o["rotation"].pop()), "rotation",
                    "expected a 3x3 list of numbers, got 2x3"),
    "not a number": ("cooperative/label_world/000011.json",
                     lambda p: _set(p, lambda o: o[0]["world_8_points"][2].__setitem__(1, "12,5")),
                     "[0].world_8_points[2][1]", "expected a number, got the string '12,5'"),
    "missing image": ("infrastructure-side/image/000100.jpg", lambda p: p.unlink(),
                      "(image)", "expected an existing JPEG file"),
    "missing image, size in intrinsic": ("infrastructure-side/image/000205.jpg", lambda p: p.unlink(),
                                         "(image)", "expected an existing JPEG file"),
    "missing data_info key": ("infrastructure-side/data_info.json",
                              lambda p: _set(p, lambda o: [e.pop("calib_virtuallidar_to_camera_path") for e in o]),
                              "[0].calib_virtuallidar_to_camera_path", "expected the key"),   # 000205, listed first
    "bad offset": ("cooperative/data_info.json",
                   lambda p: _set(p, lambda o: o[2]["system_error_offset"].__setitem__("delta_x", "x")),
                   "[2].system_error_offset.delta_x", "expected a number"),
}


@pytest.mark.parametrize("name", sorted(_BREAKS))
def test_broken_copies_fail_with_one_line_naming_file_and_field(fixture_dir, tmp_path, name):
    src, _ = fixture_dir
    before_src = _tree_digest(src)
    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    rel, breaker, field_name, expected = _BREAKS[name]
    breaker(broken / rel)
    before_broken = _tree_digest(broken)
    with pytest.raises(DatasetError) as info:
        load_pairs(broken)
    msg = str(info.value)
    assert "\n" not in msg
    assert msg.startswith(f"{(broken / rel).absolute()}: {field_name}: "), msg
    assert expected in msg
    assert info.value.field == field_name
    assert pickle.loads(pickle.dumps(info.value)).args == info.value.args
    assert _tree_digest(broken) == before_broken      # reading never writes
    assert _tree_digest(src) == before_src


_UNUSABLE = {   # rotation as written -> what the one-line error says
    "singular": ([[1, 0, 0], [0, 1, 0], [1, 0, 0]], r"det 0 \(singular\)"),
    "reflection": ([[-1, 0, 0], [0, 1, 0], [0, 0, 1]], r"det -1 \(a reflection\)"),
    "NaN": ([[1, 0, 0], [0, "nan", 0], [0, 0, 1]], r"rotation\[1\]\[1\]: expected a finite number"),
}


@pytest.mark.parametrize("name", sorted(_UNUSABLE))
def test_unusable_calibration_is_one_line_naming_file_and_field(fixture_dir, tmp_path, name):
    src, _ = fixture_dir
    broken = tmp_path / "broken"
    shutil.copytree(src, broken)
    path = broken / "infrastructure-side/calib/virtuallidar_to_camera/000205.json"
    rotation, said = _UNUSABLE[name]
    _set(path, lambda o: o.__setitem__("rotation", rotation))
    with pytest.raises(DatasetError) as info:
        load_pairs(broken)
    msg = str(info.value)
    assert "\n" not in msg and msg.startswith(f"{path.absolute()}: rotation"), msg
    assert re.search(said, msg), msg


def test_non_rigid_calibration_is_used_as_released(fixture_dir, tmp_path):
    """A map far from any rotation (det 2) is read, not rejected, and used exactly as written."""
    src, truth = fixture_dir
    copy = tmp_path / "copy"
    shutil.copytree(src, copy)
    path = copy / "infrastructure-side/calib/virtuallidar_to_camera/000205.json"
    A = np.array([[2.0, 0.1, 0.0], [0.0, 1.0, 0.3], [0.0, 0.0, 1.0]])
    _set(path, lambda o: o.__setitem__("rotation", A.tolist()))
    p = {q.infra_id: q for q in load_pairs(copy)}["000205"]
    _, _, T_iw, _ = _hand_poses(truth, p.vehicle_id, p.infra_id)
    T_cam_vlidar = np.linalg.inv(p.infra_cam.T_world_cam) @ T_iw
    np.testing.assert_allclose(T_cam_vlidar[:3, :3], A, atol=1e-9)
    np.testing.assert_allclose(T_cam_vlidar[:3, 3], truth.virtuallidar_to_camera["000205"][1], atol=1e-9)


def test_jpeg_size_reads_the_frame_header(tmp_path):
    import cv2
    path = tmp_path / "a.jpg"
    ok, buf = cv2.imencode(".jpg", np.zeros((37, 91, 3), np.uint8))
    path.write_bytes(buf.tobytes())
    assert jpeg_size(path) == (91, 37)
    path.write_bytes(b"\x89PNG....")
    with pytest.raises(DatasetError, match=r"a\.jpg: \(image\): expected a JPEG"):
        jpeg_size(path)


def test_reads_a_synthetic_folder(tmp_path):
    """`emiff sample` output (replay/synthetic, written by another module) reads cleanly and consistently."""
    from emiff_cli.sample_cmd import main as sample_main
    out = tmp_path / "syn"
    assert sample_main([str(out), "--pairs", "6", "--seed", "3", "--image-size", "96x64",
                        "--frames-per-scene", "2", "--workers", "1"]) == 0
    before = _tree_digest(out)
    pairs = load_pairs(out)
    assert len(pairs) == 6
    split = json.loads((out / "cooperative-split-data.json").read_text())["cooperative_split"]
    for name in ("train", "val", "test"):
        assert [p.vehicle_id for p in load_pairs(out, name)] == [p.vehicle_id for p in pairs
                                                                 if p.vehicle_id in set(split[name])]
    assert sum(len(load_pairs(out, name)) for name in ("train", "val", "test")) == 6
    for p in pairs:
        for T in (p.T_world_vehicle_lidar, p.vehicle_cam.T_world_cam, p.infra_cam.T_world_cam, p.E_v, p.E_i):
            assert T.shape == (4, 4) and np.isfinite(T).all()
        assert np.isfinite(p.P_v).all() and np.isfinite(p.P_i).all()
        assert (p.vehicle_cam.width, p.vehicle_cam.height) == (p.infra_cam.width, p.infra_cam.height) == (96, 64)
        assert len(p.gt_boxes) > 0 and np.isfinite(p.gt_boxes).all() and (p.gt_boxes[:, 3:6] > 0).all()
        # independent check of the pose chain: the generator's own vehicle-frame labels (label/lidar, at the
        # point-cloud stamp) lie next to the cooperative world boxes mapped into vehicle_lidar
        lidar = json.loads((out / f"vehicle-side/label/lidar/{p.vehicle_id}.json").read_text())
        centres = np.array([[float(o["3d_location"][k]) for k in "xyz"] for o in lidar])       # (M, 3)
        gap = np.linalg.norm(p.gt_boxes[:, None, :3] - centres[None], axis=-1).min(axis=1)     # (N,)
        assert gap.max() < 2.0, gap.max()
    async_pairs = load_pairs(out, async_k=1)
    assert 0 < len(async_pairs) < 6 and all(p.time_diff_ms > 0 for p in async_pairs)
    assert _tree_digest(out) == before
