"""`emiff sample --release-quirks`: the released files' forms (replay/synthetic/quirks.py, docs/dataset.md),
read back with plain json. The infrastructure camera is non-rigid as released (det 0.81) and the labels,
projected with the raw written matrices, still land on the drawn cars' pixels in both views."""
from __future__ import annotations

import json
import logging
from pathlib import Path

import numpy as np
import pytest

from replay.synthetic import layout
from replay.synthetic.dataset import generate
from replay.synthetic.render import render_view
from replay.synthetic.scene import build_scene
from tests.replay.test_synthetic import FRAMES, PAIRS, SEED, SIZE, _T, _check_view, _clean, _load, _project

N_SCENES = PAIRS // FRAMES


@pytest.fixture(scope="module")
def release(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("syn_release") / "dair"
    generate(out, PAIRS, SEED, SIZE, FRAMES, workers=1, progress=None, release_quirks=True)
    return out


def _infra_index(entry: dict) -> int:
    """Index of an infra frame inside its scene, from its valid range (the flat one is wider)."""
    return int(entry["image_path"][-10:-4]) - int(entry["valid_batch_splits"][0]["batch_start_id"])


def _vehicle_index(entry: dict) -> int:
    """Index of a vehicle frame inside its scene (its flat batch ids are infra ids, not vehicle ids)."""
    return (int(entry["image_path"][-10:-4]) - layout.VEH_ID_OFFSET) % FRAMES


def test_every_release_form_is_written(release):
    veh = _load(release / "vehicle-side/data_info.json")
    inf = _load(release / "infrastructure-side/data_info.json")
    coop = _load(release / "cooperative/data_info.json")
    assert len(veh) == len(inf) == PAIRS and len(coop) == PAIRS + N_SCENES    # one repeated vehicle frame a scene
    vids = [c["vehicle_image_path"][-10:-4] for c in coop]
    assert len(set(vids)) == PAIRS
    vehicle_ids = {e["image_path"][-10:-4] for e in veh}
    for e in inf:
        assert {"camera_ip", "camera_id", "lidar_id"} <= set(e) and "ip" not in e
        (r,) = e["valid_batch_splits"]
        assert int(e["batch_start_id"]) <= int(r["batch_start_id"]) <= int(r["batch_end_id"]) < int(e["batch_end_id"])
        A = np.array(_load(release / "infrastructure-side" / e["calib_virtuallidar_to_camera_path"])["rotation"])
        assert np.linalg.det(A) == pytest.approx(0.81, abs=1e-6) and np.abs(A @ A.T - np.eye(3)).max() > 0.2
        dump = _load(release / "infrastructure-side" / e["calib_camera_intrinsic_path"])
        assert {"header", "P", "R", "roi", "distortion_model", "binning_x", "serial_number"} <= set(dump)
        assert not np.allclose(np.reshape(dump["P"], (3, 4))[:, :3], np.reshape(dump["cam_K"], (3, 3)))
        for lab in _load(release / "infrastructure-side" / e["label_camera_std_path"]):
            assert all(isinstance(lab[k], str) for k in ("truncated_state", "occluded_state", "alpha"))
            assert all(isinstance(v, str) for v in lab["3d_location"].values())
    for e in veh:
        assert e["batch_start_id"] not in vehicle_ids
        l2n = _load(release / "vehicle-side" / e["calib_lidar_to_novatel_path"])
        assert l2n["frame"] == "ENU" and {"header", "child_frame_id", "transform"} <= set(l2n)
    assert all(isinstance(c["system_error_offset"], dict) for c in coop)
    labels = [lab for c in coop for lab in _load(release / c["cooperative_label_path"])]
    assert {lab["type"] for lab in labels} <= {"car", "van", "truck", "bus"}
    assert not any("system_error_offset" in lab for lab in labels)
    derived = [lab for lab in labels if "rotation" not in lab]
    assert derived and all(lab["occluded_state"] == "3" and isinstance(lab["alpha"], str) for lab in derived)
    two_d = [lab for e in veh for lab in _load(release / "vehicle-side" / e["label_camera_std_path"])
             if lab["3d_dimensions"] == {"h": 0, "w": 0, "l": 0}]
    assert two_d and all(type(v) is int for lab in two_d for v in lab["3d_dimensions"].values())
    states = {lab["occluded_state"] for e in inf for lab in _load(release / "infrastructure-side" / e["label_lidar_std_path"])}
    assert "3" in states


def test_labels_project_onto_the_drawn_cars_with_the_raw_non_rigid_matrices(release):
    """world_8_points -> raw calibration chains (virtuallidar_to_camera NOT a rotation, cam_K as written)
    -> the car's own pixels; the repeated pairs (vehicle frame j, infra frame j+1) included."""
    veh = {e["image_path"][-10:-4]: e for e in _load(release / "vehicle-side/data_info.json")}
    inf = {e["image_path"][-10:-4]: e for e in _load(release / "infrastructure-side/data_info.json")}
    vs, is_ = release / "vehicle-side", release / "infrastructure-side"
    checked = {"vehicle": 0, "infra": 0}
    for c in _load(release / "cooperative/data_info.json"):
        v, i = veh[c["vehicle_image_path"][-10:-4]], inf[c["infrastructure_image_path"][-10:-4]]
        k_v, k_i = _vehicle_index(v), _infra_index(i)
        scene = build_scene(SEED, int(v["batch_id"]), FRAMES, *SIZE)
        T_world_lidar = _T(_load(vs / v["calib_novatel_to_world_path"])) @ \
            _T(_load(vs / v["calib_lidar_to_novatel_path"])["transform"])
        v2w = _load(is_ / i["calib_virtuallidar_to_world_path"])
        T_world_vl = _T(v2w)
        T_world_vl[:2, 3] += [float(v2w["relative_error"][k] or 0.0) for k in ("delta_x", "delta_y")]
        K_v = np.reshape(_load(vs / v["calib_camera_intrinsic_path"])["cam_K"], (3, 3))
        K_i = np.reshape(_load(is_ / i["calib_camera_intrinsic_path"])["cam_K"], (3, 3))
        E_v = _T(_load(vs / v["calib_lidar_to_camera_path"])) @ np.linalg.inv(T_world_lidar)
        E_i = _T(_load(is_ / i["calib_virtuallidar_to_camera_path"])) @ np.linalg.inv(T_world_vl)
        dt_s = (int(i["image_timestamp"]) - int(v["image_timestamp"])) / 1e6
        ids = {"vehicle": render_view(scene, k_v, "vehicle")[1], "infra": render_view(scene, k_i, "infra")[1]}
        for lab, car in zip(_load(release / c["cooperative_label_path"]), scene.labelled(k_v)):
            w8 = np.array(lab["world_8_points"], float)
            v_world = scene.T_world_L[:3, :3] @ scene.cars[car].velocity_L()
            for side, K, E, pts, k in (("vehicle", K_v, E_v, w8, k_v), ("infra", K_i, E_i, w8 + v_world * dt_s, k_i)):
                alone = render_view(scene, k, side, only=[car], background=False)[1]
                if _clean(ids[side], alone, car + 1):
                    _check_view(K, E, pts, ids[side], car + 1)
                    checked[side] += 1
    assert checked["vehicle"] >= 8 and checked["infra"] >= 8, checked


def test_reader_keeps_the_first_pair_and_projects_the_same(release, caplog):
    from emiff_core.data import load_pairs
    with caplog.at_level(logging.WARNING, logger="emiff_core.data.dair"):
        pairs = load_pairs(release)
    warned = [r.getMessage() for r in caplog.records if r.levelno == logging.WARNING]
    assert len(warned) == 1 and f"{N_SCENES} cooperative pairs repeat a vehicle frame" in warned[0]
    assert len(pairs) == PAIRS and all(int(p.infra_id) - int(pairs[0].infra_id) >= 0 for p in pairs)
    for p in pairs:
        assert np.linalg.det(p.E_i[:3, :3]) == pytest.approx(0.81, abs=1e-6)
    # the first frame of each scene: the reader's K·E_i (non-rigid) puts clean cars' centres on their pixels
    batch = {e["image_path"][-10:-4]: int(e["batch_id"]) for e in _load(release / "vehicle-side/data_info.json")}
    checked = 0
    for p in pairs[::FRAMES]:
        scene = build_scene(SEED, batch[p.vehicle_id], FRAMES, *SIZE)
        ids = render_view(scene, 0, "infra")[1]
        dt_s = (p.infra_stamp_us - p.vehicle_stamp_us) / 1e6
        R_lidar_world = np.linalg.inv(p.T_world_vehicle_lidar)[:3, :3]
        for box, car in zip(p.gt_boxes, scene.labelled(0)):
            if _clean(ids, render_view(scene, 0, "infra", only=[car], background=False)[1], car + 1):
                c = box[:3] + R_lidar_world @ scene.T_world_L[:3, :3] @ scene.cars[car].velocity_L() * dt_s
                uv, z = _project(p.infra_cam.K, p.E_i, c[None])
                u, w = np.round(uv[0]).astype(int)
                assert z[0] > 0 and ids[w, u] == car + 1
                checked += 1
    assert checked >= 4
    # VIC-Async-k uses the valid ranges: k = 4 takes the first frame of scene 1 (infra 000006) to 000002,
    # a frame of scene 0 that exists and lies inside scene 1's wide flat range; it is dropped (no pair
    # across scenes), and every other i-k is before its scene or missing
    k = FRAMES + layout.INF_BATCH_GAP - 2
    first_of_1 = _load(release / "infrastructure-side/data_info.json")[FRAMES]
    assert int(first_of_1["batch_start_id"]) <= int(first_of_1["image_path"][-10:-4]) - k
    assert load_pairs(release, async_k=k) == []


def test_release_quirks_option_of_the_cli(tmp_path):
    from emiff_cli.sample_cmd import main
    out = tmp_path / "q"
    assert main([str(out), "--pairs", "3", "--seed", "1", "--image-size", "96x64", "--frames-per-scene", "3",
                 "--workers", "1", "--release-quirks"]) == 0
    A = np.array(json.loads((out / "infrastructure-side/calib/virtuallidar_to_camera/000000.json").read_text())["rotation"])
    assert np.linalg.det(A) == pytest.approx(0.81, abs=1e-6)
    assert len(json.loads((out / "cooperative/data_info.json").read_text())) == 4
