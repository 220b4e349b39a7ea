"""The reader on the facts measured on released DAIR-V2X-C files (docs/dataset.md), one test per fact.

The fixture (tests/core/dair_fixture.py) writes each variant; every test first checks that the variant
is really in the files, then that the reader accepts it and reads the right numbers from it.
"""
from __future__ import annotations

import json
import logging
import shutil
from pathlib import Path

import numpy as np
import pytest

from emiff_core.data import DatasetError, load_pairs
from tests.core.dair_fixture import DUPLICATE_PAIR, NON_RIGID, NON_RIGID_M, PAIRS, write_dair_fixture


@pytest.fixture(scope="module")
def fixture_dir(tmp_path_factory):
    root = tmp_path_factory.mktemp("dair_release")
    return root, write_dair_fixture(root)


def _json(path: Path):
    return json.loads(path.read_text())


def _infra_entry(root: Path, iid: str) -> dict:
    return next(e for e in _json(root / "infrastructure-side/data_info.json") if e["image_path"].endswith(f"{iid}.jpg"))


def test_non_rigid_infrastructure_camera_is_read_as_written(fixture_dir):
    root, truth = fixture_dir
    for iid in NON_RIGID:
        A = np.array(_json(root / f"infrastructure-side/calib/virtuallidar_to_camera/{iid}.json")["rotation"], float)
        assert np.linalg.det(A) == pytest.approx(0.81, abs=2e-3)            # the released kind (det ~0.81)
        assert np.abs(A @ A.T - np.eye(3)).max() > 0.2
    pairs = {p.infra_id: p for p in load_pairs(root)}
    for iid in NON_RIGID:
        p = pairs[iid]
        T_iw = np.eye(4)
        T_iw[:3, :3], T_iw[:3, 3] = truth.virtuallidar_to_world[iid]
        T_iw[:2, 3] += truth.delta[iid]
        T_cam_vlidar = np.linalg.inv(p.infra_cam.T_world_cam) @ T_iw
        R, t = truth.virtuallidar_to_camera[iid]
        np.testing.assert_allclose(T_cam_vlidar[:3, :3], R, atol=1e-9)
        np.testing.assert_allclose(T_cam_vlidar[:3, 3], t, atol=1e-9)
        # K·(M·R) = (K·M)·R: the labels project as with a rigid camera whose intrinsics are K·M
        X = np.array([20.0, 3.0, -1.0, 1.0])
        rigid_R = np.linalg.solve(NON_RIGID_M, R)
        assert abs(np.linalg.det(rigid_R) - 1) < 1e-3
        uvw = truth.K_i[iid] @ NON_RIGID_M @ np.hstack([rigid_R, np.linalg.solve(NON_RIGID_M, t)[:, None]]) \
            @ np.linalg.inv(T_iw) @ p.T_world_vehicle_lidar @ X
        got = p.P_i @ X
        np.testing.assert_allclose(got[:2] / got[2], uvw[:2] / uvw[2], atol=1e-6)


def test_both_batch_key_forms_valid_ranges_win(fixture_dir, tmp_path):
    root, _ = fixture_dir
    e = _infra_entry(root, "000205")
    assert (e["batch_start_id"], e["batch_end_id"]) == ("000000", "000300") and len(e["valid_batch_splits"]) == 2
    # k=105: 000205 -> 000100 exists and lies in the flat range, but not in the valid range 200-210
    assert load_pairs(root, async_k=105) == []
    copy = tmp_path / "flat_only"
    shutil.copytree(root, copy)
    info = copy / "infrastructure-side/data_info.json"
    entries = _json(info)
    for entry in entries:
        entry.pop("valid_batch_splits", None)
    info.write_text(json.dumps(entries))
    # with the flat range alone, the same k keeps the pair (and still drops those before the flat start)
    assert [(p.vehicle_id, p.infra_id) for p in load_pairs(copy, async_k=105)] == [("000012", "000100")]


def test_vehicle_flat_batch_ids_are_not_vehicle_ids_and_are_not_read(fixture_dir, tmp_path):
    root, _ = fixture_dir
    entries = _json(root / "vehicle-side/data_info.json")
    vehicle_ids = {e["image_path"][-10:-4] for e in entries}
    assert all(e["batch_start_id"] not in vehicle_ids for e in entries)
    copy = tmp_path / "copy"
    shutil.copytree(root, copy)
    for e in entries:
        e["batch_start_id"], e["batch_end_id"] = "not an id", ""
    (copy / "vehicle-side/data_info.json").write_text(json.dumps(entries))
    assert [(p.vehicle_id, p.infra_id) for p in load_pairs(copy, async_k=1)] == \
        [(p.vehicle_id, p.infra_id) for p in load_pairs(root, async_k=1)]


def test_system_error_offset_int_zero_and_float(fixture_dir):
    root, _ = fixture_dir
    coop = _json(root / "cooperative/data_info.json")
    off = coop[2]["system_error_offset"]
    assert type(off["delta_x"]) is int and off["delta_x"] == 0 and off["delta_y"] == 0.6600000000000001
    p = {q.infra_id: q for q in load_pairs(root)}["000101"]
    assert p.system_error_offset == (0.0, 0.6600000000000001)


def test_relative_error_with_empty_deltas_is_zero(fixture_dir):
    root, _ = fixture_dir
    assert _json(root / "infrastructure-side/calib/virtuallidar_to_world/000204.json")["relative_error"] == \
        {"delta_x": "", "delta_y": ""}
    p = {q.vehicle_id: q for q in load_pairs(root, async_k=1)}["000012"]
    assert p.infra_id == "000204" and p.system_error_offset == (0.0, 0.0)


def test_label_world_release_forms(fixture_dir):
    """Lower/mixed-case types, infra-derived objects (string states/alpha, no rotation), a 2D-only car."""
    root, truth = fixture_dir
    items = _json(root / "cooperative/label_world/000010.json")
    assert [o["type"] for o in items] == ["car", "Car", "van", "Pedestrian", "TRUCK"]
    two_d, infra_derived = items[1], items[2]
    assert two_d["3d_dimensions"] == {"h": 0, "w": 0, "l": 0}
    assert "rotation" not in infra_derived and "system_error_offset" not in infra_derived
    assert infra_derived["occluded_state"] == "3" and isinstance(infra_derived["alpha"], str)
    np.testing.assert_allclose([infra_derived["3d_location"][k] for k in "xyz"],
                               np.mean(infra_derived["world_8_points"], axis=0), atol=1e-9)
    p = {q.vehicle_id: q for q in load_pairs(root)}["000010"]
    assert p.gt_types == ("car", "van")                     # 2D-only car, Pedestrian, zero-height TRUCK skipped
    np.testing.assert_allclose(p.gt_corners_world, truth.corners_world["000010"], atol=1e-12)


def test_single_side_labels_with_string_states_are_not_a_problem(fixture_dir):
    root, _ = fixture_dir
    infra = _json(root / "infrastructure-side/label/camera/000100.json")[0]
    assert infra["occluded_state"] == "3" and infra["3d_location"]["x"] == "27.08"
    vehicle = _json(root / "vehicle-side/label/camera/000010.json")
    assert [o["3d_dimensions"] for o in vehicle] == [{"h": 0, "w": 0, "l": 0}] * 2
    assert len(load_pairs(root)) == len(PAIRS)


def test_infra_intrinsic_as_a_camera_info_dump_uses_cam_K(fixture_dir):
    root, truth = fixture_dir
    dump = _json(root / "infrastructure-side/calib/camera_intrinsic/000205.json")
    for key in ("header", "roi", "R", "P", "distortion_model", "binning_x", "serial_number"):
        assert key in dump
    P, K = np.array(dump["P"]).reshape(3, 4), np.array(dump["cam_K"]).reshape(3, 3)
    assert not np.allclose(P[:, :3], K)
    p = {q.infra_id: q for q in load_pairs(root)}["000205"]
    np.testing.assert_array_equal(p.infra_cam.K, truth.K_i["000205"])
    assert (p.infra_cam.width, p.infra_cam.height) == (dump["width"], dump["height"])


def test_lidar_to_novatel_with_header_frame_and_child_frame_id(fixture_dir):
    root, truth = fixture_dir
    obj = _json(root / "vehicle-side/calib/lidar_to_novatel/000010.json")
    assert obj["frame"] == "ENU" and "child_frame_id" in obj and "header" in obj and "transform" in obj
    p = {q.vehicle_id: q for q in load_pairs(root)}["000010"]
    T_nw, T_ln = np.eye(4), np.eye(4)
    T_nw[:3, :3], T_nw[:3, 3] = truth.novatel_to_world["000010"]
    T_ln[:3, :3], T_ln[:3, 3] = truth.lidar_to_novatel["000010"]
    np.testing.assert_allclose(p.T_world_vehicle_lidar, T_nw @ T_ln, atol=1e-9)


def test_one_vehicle_frame_in_two_pairs_keeps_the_first_and_warns_once(fixture_dir, caplog):
    root, _ = fixture_dir
    coop = _json(root / "cooperative/data_info.json")
    vids = [e["vehicle_image_path"][-10:-4] for e in coop]
    assert vids.count(DUPLICATE_PAIR[0]) == 2 and len(coop) == len(PAIRS) + 1
    with caplog.at_level(logging.WARNING, logger="emiff_core.data.dair"):
        pairs = load_pairs(root)
    assert [(p.vehicle_id, p.infra_id) for p in pairs] == PAIRS          # the first pair of 000010 (infra 000100)
    warnings = [r for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warnings) == 1 and "1 cooperative pairs repeat a vehicle frame" in warnings[0].getMessage()
    with caplog.at_level(logging.WARNING, logger="emiff_core.data.dair"):
        caplog.clear()
        assert [p.vehicle_id for p in load_pairs(root, "val")] == ["000011"]   # no repeat in this split
    assert not [r for r in caplog.records if r.levelno == logging.WARNING]


def test_example_style_split_file_with_only_train(fixture_dir, tmp_path):
    root, _ = fixture_dir
    split = tmp_path / "example-cooperative-split-data.json"
    split.write_text(json.dumps({"cooperative_split": {"train": ["000010", "000011", "000012"], "val": [],
                                                       "test": []}}))
    assert [p.vehicle_id for p in load_pairs(root, "train", split_file=split)] == [v for v, _ in PAIRS]
    assert load_pairs(root, "val", split_file=split) == []
    with pytest.raises(DatasetError, match=r"cooperative_split\.test_A: expected one of \['test', 'train', 'val'\]"):
        load_pairs(root, "test_A", split_file=split)


def test_every_pair_rebuilt_with_written_matrices_only(tmp_path):
    """A fresh copy of the fixture reads the same (the module fixture is not special)."""
    truth = write_dair_fixture(tmp_path / "again")
    pairs = load_pairs(truth.root)
    assert [(p.vehicle_id, p.infra_id) for p in pairs] == PAIRS
    assert {p.infra_id for p in pairs if abs(np.linalg.det(p.E_i[:3, :3]) - 1) > 0.1} == \
        set(NON_RIGID) & {i for _, i in PAIRS}


def test_repeated_vehicle_frame_gives_one_frame_in_results_and_evaluation(fixture_dir, tmp_path, capsys):
    """emiff eval on the fixture (4 cooperative entries, 3 vehicle frames) equals emiff eval on a copy
    without the repeated entry: 3 frames, the same numbers."""
    from emiff_cli import eval_cmd
    from emiff_core.results import write_results
    root, truth = fixture_dir
    res_dir = tmp_path / "res"
    for vid in ("000010", "000011"):
        boxes = truth.boxes[vid]
        write_results(res_dir, vid, boxes, np.linspace(0.9, 0.8, len(boxes)), 100)
    single = tmp_path / "single"
    shutil.copytree(root, single)
    coop = _json(single / "cooperative/data_info.json")
    (single / "cooperative/data_info.json").write_text(json.dumps(coop[:len(PAIRS)]))
    out = {}
    for name, data in (("repeated", root), ("single", single)):
        assert eval_cmd.main(["--results", str(res_dir), "--data", str(data), "--split", "all", "--json"]) == 0
        out[name] = json.loads(capsys.readouterr().out.strip().splitlines()[-1])
    assert out["repeated"] == out["single"] and out["repeated"]["frames"] == 3
    assert out["repeated"]["bev"]["0.5"]["overall"] == 66.67
