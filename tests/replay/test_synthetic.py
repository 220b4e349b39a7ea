"""Synthetic DAIR-V2X-C scenes (`emiff sample`): the files are read back with plain json and checked
against the format (docs/architecture.md#the-dair-v2x-c-folder, docs/dataset.md#vic-async-k-which-batch-range) and against the rendered pixels, independently of the
writer's own helpers (only the scene and the renderer are reused, to know which pixels are which car).
"""
from __future__ import annotations

import json
from pathlib import Path

import cv2
import numpy as np
import pytest

from replay.synthetic import layout
from emiff_cli.sample_cmd import main
from replay.synthetic.dataset import generate
from replay.synthetic.pcd import read_pcd_binary
from replay.synthetic.render import render_view
from replay.synthetic.scene import build_scene

SEED, PAIRS, FRAMES, SIZE = 7, 6, 3, (320, 180)
SHRINK = 0.4   # shrunken corners stay inside every body part of every car type (render.PARTS)


@pytest.fixture(scope="module")
def data(tmp_path_factory) -> Path:
    out = tmp_path_factory.mktemp("syn") / "dair"
    generate(out, PAIRS, SEED, SIZE, FRAMES, workers=1, progress=None)
    return out


def _load(p: Path):
    return json.loads(p.read_text())


def _T(rt: dict) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3] = np.array(rt["rotation"], float)
    T[:3, 3] = np.array(rt["translation"], float).reshape(3)
    return T


def _project(K, T_cam_src, pts):
    cam = pts @ T_cam_src[:3, :3].T + T_cam_src[:3, 3]
    uv = cam @ np.asarray(K).T
    return uv[:, :2] / uv[:, 2:3], cam[:, 2]


def _pairs(root: Path):
    """Per pair: vehicle id, infra id, and the calibrations the chains of docs/architecture.md#frames-and-calibration need, read with json."""
    veh = {e["image_path"][-10:-4]: e for e in _load(root / "vehicle-side/data_info.json")}
    inf = {e["image_path"][-10:-4]: e for e in _load(root / "infrastructure-side/data_info.json")}
    for c in _load(root / "cooperative/data_info.json"):
        vid, iid = c["vehicle_image_path"][-10:-4], c["infrastructure_image_path"][-10:-4]
        v, i = veh[vid], inf[iid]
        vs, is_ = root / "vehicle-side", root / "infrastructure-side"
        T_world_lidar = _T(_load(vs / v["calib_novatel_to_world_path"])) @ _T(_load(vs / v["calib_lidar_to_novatel_path"])["transform"])
        vl2w = _load(is_ / i["calib_virtuallidar_to_world_path"])
        T_world_vl = _T(vl2w)
        d = vl2w["relative_error"]
        T_world_vl[:2, 3] += [float(d["delta_x"] or 0.0), float(d["delta_y"] or 0.0)]   # "" reads as 0 (docs/architecture.md#the-dair-v2x-c-folder)
        yield dict(vid=vid, iid=iid, v=v, i=i, coop=c, T_world_lidar=T_world_lidar, T_world_vl=T_world_vl,
                   K_v=np.reshape(_load(vs / v["calib_camera_intrinsic_path"])["cam_K"], (3, 3)),
                   K_i=np.reshape(_load(is_ / i["calib_camera_intrinsic_path"])["cam_K"], (3, 3)),
                   T_vcam_lidar=_T(_load(vs / v["calib_lidar_to_camera_path"])),
                   T_icam_vl=_T(_load(is_ / i["calib_virtuallidar_to_camera_path"])),
                   labels=_load(root / c["cooperative_label_path"]))


def _clean(ids_full: np.ndarray, ids_alone: np.ndarray, obj: int) -> bool:
    """Visible, unoccluded, untruncated: every interior pixel of its silhouette (drawn alone) shows it in the
    full render, and it does not touch the border. (Edge pixels differ: against the ground the z-buffer
    rejects the rasteriser's boundary pixels that an empty background keeps.)"""
    alone = (ids_alone == obj).astype(np.uint8)
    interior = cv2.erode(alone, np.ones((3, 3), np.uint8)).astype(bool)
    a = alone.astype(bool)
    border = a[0].any() or a[-1].any() or a[:, 0].any() or a[:, -1].any()
    return int(interior.sum()) >= 20 and not border and bool((ids_full[interior] == obj).all())


def _check_view(K, T_cam_src, corners_src, ids, obj) -> None:
    """Centre and shrunken corners land on the car's pixels; the car's pixels lie in the projected box."""
    centre = corners_src.mean(0)
    pts = np.vstack([centre, centre + SHRINK * (corners_src - centre)])
    uv, z = _project(K, T_cam_src, pts)
    assert (z > 0).all()
    px = np.round(uv).astype(int)
    got = ids[px[:, 1], px[:, 0]]
    assert (got == obj).all(), f"car {obj}: projected points hit ids {got.tolist()}"
    uv8, _ = _project(K, T_cam_src, corners_src)
    hull = np.zeros(ids.shape, np.uint8)
    cv2.fillConvexPoly(hull, cv2.convexHull(np.round(uv8 * 16).astype(np.int32)), 1, shift=4)
    hull = cv2.dilate(hull, np.ones((3, 3), np.uint8)).astype(bool)
    assert not ((ids == obj) & ~hull).any(), f"car {obj}: pixels outside its projected GT box"


def test_gt_boxes_project_onto_the_cars_pixels_in_both_views(data):
    """Vehicle: world_8_points -> (novatel_to_world ∘ lidar_to_novatel)^-1 -> lidar_to_camera -> cam_K.
    Infra: world_8_points moved by the car's motion over (infra - vehicle) image time -> (virtuallidar_to_world
    + relative_error)^-1 -> virtuallidar_to_camera -> cam_K. Both check the centre and shrunken corners."""
    checked = {"vehicle": 0, "infra": 0}
    for p in _pairs(data):
        k = int(p["i"]["image_path"][-10:-4]) - int(p["i"]["batch_start_id"])
        scene = build_scene(SEED, int(p["v"]["batch_id"]), FRAMES, *SIZE)
        order = scene.labelled(k)
        assert len(order) == len(p["labels"])
        dt_s = (int(p["i"]["image_timestamp"]) - int(p["v"]["image_timestamp"])) / 1e6
        ids = {s: render_view(scene, k, s)[1] for s in ("vehicle", "infra")}
        for lab, car in zip(p["labels"], order):
            w8 = np.array(lab["world_8_points"], float)
            v_world = scene.T_world_L[:3, :3] @ scene.cars[car].velocity_L()
            views = {"vehicle": (p["K_v"], p["T_vcam_lidar"] @ np.linalg.inv(p["T_world_lidar"]), w8),
                     "infra": (p["K_i"], p["T_icam_vl"] @ np.linalg.inv(p["T_world_vl"]), w8 + v_world * dt_s)}
            for side, (K, T_cam_world, pts) in views.items():
                alone = render_view(scene, k, side, only=[car], background=False)[1]
                if _clean(ids[side], alone, car + 1):
                    _check_view(K, T_cam_world, pts, ids[side], car + 1)
                    checked[side] += 1
    assert checked["vehicle"] >= 8 and checked["infra"] >= 8, checked


def test_single_side_labels_agree_with_the_cooperative_ones(data):
    """label/camera (vehicle LiDAR frame, image time) = world_8_points mapped by the written calibration."""
    for p in _pairs(data):
        lab_v = _load(data / "vehicle-side" / p["v"]["label_camera_std_path"])
        centres = {(round(l["3d_dimensions"]["l"], 4), round(l["3d_dimensions"]["h"], 4)):
                   [l["3d_location"][a] for a in "xyz"] for l in lab_v}
        T_lidar_world = np.linalg.inv(p["T_world_lidar"])
        matched = 0
        for lab in p["labels"]:
            key = (round(lab["3d_dimensions"]["l"], 4), round(lab["3d_dimensions"]["h"], 4))
            if key in centres:
                c = np.array(lab["world_8_points"]).mean(0) @ T_lidar_world[:3, :3].T + T_lidar_world[:3, 3]
                assert np.allclose(c, centres[key], atol=2e-3)
                matched += 1
        assert matched >= 3
        bottoms = [l["3d_location"]["z"] - l["3d_dimensions"]["h"] / 2 for l in lab_v if l["3d_location"]["x"] < 60]
        assert np.all(np.abs(np.array(bottoms) + 1.8) < 0.2), bottoms   # LiDAR ~1.8 m up, like the anchors


def test_layout_schema_and_paths(data):
    veh = _load(data / "vehicle-side/data_info.json")
    inf = _load(data / "infrastructure-side/data_info.json")
    coop = _load(data / "cooperative/data_info.json")
    assert len(veh) == len(inf) == len(coop) == PAIRS
    veh_keys = {"image_path", "image_timestamp", "pointcloud_path", "pointcloud_timestamp", "calib_camera_intrinsic_path",
                "calib_lidar_to_camera_path", "calib_lidar_to_novatel_path", "calib_novatel_to_world_path",
                "label_camera_std_path", "label_lidar_std_path", "batch_id", "intersection_loc", "batch_start_id",
                "batch_end_id"}
    inf_keys = veh_keys - {"calib_lidar_to_camera_path", "calib_lidar_to_novatel_path", "calib_novatel_to_world_path"} \
        | {"calib_virtuallidar_to_camera_path", "calib_virtuallidar_to_world_path"}
    for side, entries, keys in (("vehicle-side", veh, veh_keys), ("infrastructure-side", inf, inf_keys)):
        for e in entries:
            assert set(e) == keys and all(isinstance(v, str) for v in e.values())
            assert e["label_lidar_std_path"].startswith("label/virtuallidar/" if side[0] == "i" else "label/lidar/")
            for k, v in e.items():
                if k.endswith("_path"):
                    assert (data / side / v).is_file(), v
                    assert len(Path(v).stem) == 6 and Path(v).stem.isdigit()
            assert abs(int(e["image_timestamp"]) - int(e["pointcloud_timestamp"])) > 1000   # µs, tens of ms apart
    for c in coop:
        assert set(c) == {"vehicle_image_path", "vehicle_pointcloud_path", "infrastructure_image_path",
                          "infrastructure_pointcloud_path", "cooperative_label_path", "system_error_offset"}
        for k, v in c.items():
            if k.endswith("_path"):
                assert (data / v).is_file(), v
        assert c["vehicle_image_path"][-10:-4] != c["infrastructure_image_path"][-10:-4]
        assert c["cooperative_label_path"][-11:-5] == c["vehicle_image_path"][-10:-4]
    img = cv2.imread(str(data / "vehicle-side" / veh[0]["image_path"]))
    assert img.shape == (SIZE[1], SIZE[0], 3)
    pts = read_pcd_binary(data / "vehicle-side" / veh[0]["pointcloud_path"])
    assert len(pts) > 1000 and np.median(pts[:, 2]) == pytest.approx(-1.8, abs=0.1)   # mostly ground


def test_calibration_and_label_schemas(data):
    for p in _pairs(data):
        vs, is_ = data / "vehicle-side", data / "infrastructure-side"
        intr = _load(vs / p["v"]["calib_camera_intrinsic_path"])
        assert len(intr["cam_K"]) == 9 and len(intr["cam_D"]) == 5
        assert intr["cam_K"][0] == pytest.approx(2180 * SIZE[0] / 1920, rel=0.03)      # K scales with the size
        for T in (p["T_world_lidar"], p["T_world_vl"], p["T_vcam_lidar"], p["T_icam_vl"]):
            assert np.allclose(T[:3, :3] @ T[:3, :3].T, np.eye(3), atol=1e-8)
        assert 1000 < p["T_world_lidar"][0, 3] and np.allclose(p["T_world_vl"][2, :3], [0, 0, 1])  # vLiDAR level
        rel = _load(is_ / p["i"]["calib_virtuallidar_to_world_path"])["relative_error"]
        sys_off = p["coop"]["system_error_offset"]
        assert (sys_off == "") == (rel["delta_x"] == "") and (sys_off == "" or sys_off == rel)
        for lab in p["labels"]:
            assert {"type", "world_8_points", "3d_dimensions", "3d_location", "rotation", "2d_box",
                    "system_error_offset"} <= set(lab)
            assert np.shape(lab["world_8_points"]) == (8, 3) and lab["type"] in ("Car", "Van", "Truck", "Bus")
        for path in (vs / p["v"]["label_lidar_std_path"], is_ / p["i"]["label_lidar_std_path"]):
            for lab in _load(path):
                assert set(lab) == {"type", "truncated_state", "occluded_state", "alpha", "2d_box", "3d_dimensions",
                                    "3d_location", "rotation"}
                assert set(lab["3d_dimensions"]) == {"h", "w", "l"} and lab["truncated_state"] in (0, 1, 2)


def test_batches_splits_and_async_frames(data):
    inf = _load(data / "infrastructure-side/data_info.json")
    by_batch: dict[str, list[dict]] = {}
    for e in inf:
        by_batch.setdefault(e["batch_id"], []).append(e)
    for entries in by_batch.values():
        ids = [int(e["image_path"][-10:-4]) for e in entries]
        assert ids == list(range(int(entries[0]["batch_start_id"]), int(entries[0]["batch_end_id"]) + 1))
        stamps = [int(e["image_timestamp"]) for e in entries]
        assert all(b - a > 20_000 for a, b in zip(stamps, stamps[1:]))   # VIC-Async-k: i-k is earlier (docs/dataset.md#vic-async-k-which-batch-range)
    split = _load(data / "cooperative-split-data.json")
    assert set(split) == {"batch_split", "vehicle_split", "infrastructure_split", "cooperative_split"}
    for key, parts in split.items():
        assert set(parts) == {"train", "val", "test"}
        sets = [set(parts[s]) for s in ("train", "val", "test")]
        assert not (sets[0] & sets[1] or sets[0] & sets[2] or sets[1] & sets[2]), key
    assert split["batch_split"]["train"] and split["batch_split"]["val"]
    veh = {e["image_path"][-10:-4]: e["batch_id"] for e in _load(data / "vehicle-side/data_info.json")}
    for s, vids in split["cooperative_split"].items():
        assert {veh[v] for v in vids} == set(split["batch_split"][s])      # split by scene
    coop = _load(data / "cooperative/data_info.json")
    vdi = {e["image_path"][-10:-4]: e for e in _load(data / "vehicle-side/data_info.json")}
    idi = {e["image_path"][-10:-4]: e for e in inf}
    for c in coop:
        dt = int(idi[c["infrastructure_image_path"][-10:-4]]["image_timestamp"]) - \
            int(vdi[c["vehicle_image_path"][-10:-4]]["image_timestamp"])
        assert abs(dt) <= 60_000


def test_infrastructure_view_sees_far_cars_better(data):
    """The stand-in is fair only if the infra camera helps at 50-100 m: far cars cover more of its pixels."""
    far_v, far_i = [], []
    for s in range(PAIRS // FRAMES):
        scene = build_scene(SEED, s, FRAMES, *SIZE)
        for k in range(FRAMES):
            x = scene.cars_in_lidar(k)
            far = [c for c in scene.labelled(k) if 50 <= x[c, 0] <= 100 and abs(x[c, 1]) < 40]
            cnt = {sd: np.bincount(render_view(scene, k, sd)[1].ravel(), minlength=len(scene.cars) + 1)
                   for sd in ("vehicle", "infra")}
            far_v += [cnt["vehicle"][c + 1] for c in far]
            far_i += [cnt["infra"][c + 1] for c in far]
    assert len(far_v) >= 10
    assert np.mean(far_i) > 2 * np.mean(far_v), (np.mean(far_i), np.mean(far_v))
    assert np.mean(np.array(far_i) > 0) > np.mean(np.array(far_v) > 0)


def _files(root: Path) -> dict[str, bytes]:
    return {str(p.relative_to(root)): p.read_bytes() for p in sorted(root.rglob("*"))
            if p.is_file() and p.suffix in (".json", ".jpg")}


def test_deterministic_by_seed_and_worker_count(tmp_path):
    generate(tmp_path / "a", 2, 11, (160, 96), 1, workers=1, progress=None)
    generate(tmp_path / "b", 2, 11, (160, 96), 1, workers=2, progress=None)
    generate(tmp_path / "c", 2, 12, (160, 96), 1, workers=1, progress=None)
    a, b, c = (_files(tmp_path / n) for n in "abc")
    assert a == b and len(a) > 20
    assert a.keys() == c.keys()
    differ = [k for k in a if a[k] != c[k]]
    assert any(k.endswith(".jpg") for k in differ) and any("label_world" in k for k in differ)


def test_failure_leaves_no_folder(tmp_path, monkeypatch):
    real, calls = layout.write_scene, []

    def second_scene_fails(root, plan, s):
        calls.append(s)
        if len(calls) == 2:
            raise KeyboardInterrupt   # as Ctrl-C mid-way
        return real(root, plan, s)

    monkeypatch.setattr(layout, "write_scene", second_scene_fails)
    out = tmp_path / "out"
    with pytest.raises(KeyboardInterrupt):
        generate(out, 2, 1, (160, 96), 1, workers=1, progress=None)
    assert calls == [0, 1] and not out.exists() and not (tmp_path / "out.partial").exists()


def test_cli_refuses_non_empty_output_and_bad_size(tmp_path, capsys):
    out = tmp_path / "full"
    out.mkdir()
    (out / "x").write_text("keep me")
    assert main([str(out), "--pairs", "1"]) == 2
    err = capsys.readouterr().err.strip()
    assert "not empty" in err and str(out) in err and "\n" not in err
    assert (out / "x").read_text() == "keep me"
    with pytest.raises(SystemExit):
        main([str(tmp_path / "new"), "--image-size", "960by540"])
    assert "expected WxH" in capsys.readouterr().err


def test_reader_load_pairs_sees_the_same_pixels(data):
    """emiff_core.data.dair.load_pairs (another module) on this folder: its K·E_v / K·E_i put each clean
    car's GT centre on that car's pixels (infra: centre moved by the car's motion over the time offset)."""
    from emiff_core.data.dair import load_pairs
    pairs = load_pairs(data)
    assert [p.vehicle_id for p in pairs] == [c["vehicle_image_path"][-10:-4]
                                             for c in _load(data / "cooperative/data_info.json")]
    batch = {e["image_path"][-10:-4]: int(e["batch_id"]) for e in _load(data / "vehicle-side/data_info.json")}
    checked = 0
    for p in pairs[::FRAMES]:                       # first frame of each batch
        scene = build_scene(SEED, batch[p.vehicle_id], FRAMES, *SIZE)
        order = scene.labelled(0)
        assert len(order) == len(p.gt_boxes) and p.time_diff_ms == 0
        dt_s = (p.infra_stamp_us - p.vehicle_stamp_us) / 1e6
        R_lidar_world = np.linalg.inv(p.T_world_vehicle_lidar)[:3, :3]
        ids = {s: render_view(scene, 0, s)[1] for s in ("vehicle", "infra")}
        for box, car in zip(p.gt_boxes, order):
            v = R_lidar_world @ scene.T_world_L[:3, :3] @ scene.cars[car].velocity_L()
            for side, K, E, c in (("vehicle", p.vehicle_cam.K, p.E_v, box[:3]), ("infra", p.infra_cam.K, p.E_i, box[:3] + v * dt_s)):
                if _clean(ids[side], render_view(scene, 0, side, only=[car], background=False)[1], car + 1):
                    uv, z = _project(K, E, c[None])
                    u, w = np.round(uv[0]).astype(int)
                    assert z[0] > 0 and ids[side][w, u] == car + 1
                    checked += 1
    assert checked >= 10


def test_traffic_in_range_and_not_overlapping(data):
    """10-40 cars in the vehicle's 0-100 m range (centres, vehicle LiDAR frame via the written calibration);
    no two boxes overlap in bird's eye view."""
    for p in _pairs(data):
        w8 = np.array([lab["world_8_points"] for lab in p["labels"]], float)          # (N,8,3)
        T = np.linalg.inv(p["T_world_lidar"])
        c = w8.mean(1) @ T[:3, :3].T + T[:3, 3]
        assert 10 <= int(((c[:, 0] >= 0) & (c[:, 0] <= 100) & (np.abs(c[:, 1]) < 40)).sum()) <= 40
        feet = (w8[:, :4, :2] - w8[:, :1, :2].mean(0)).astype(np.float32)             # bottom faces, local origin
        for a in range(len(feet)):
            for b in range(a + 1, len(feet)):
                area, _ = cv2.intersectConvexConvex(feet[a], feet[b])
                assert area < 1e-3, (p["vid"], a, b, area)
