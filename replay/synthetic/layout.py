"""Writes a synthetic data set in the released DAIR-V2X-C layout and schemas (docs/architecture.md#the-dair-v2x-c-folder, docs/dataset.md#vic-async-k-which-batch-range).

One scene = one batch: `write_scene` renders and writes every file of its frames and returns their
data_info entries; `write_dataset` runs the scenes (in worker processes if asked: each scene depends only
on (seed, scene index), so the bytes do not depend on the worker count), then writes the three
data_info.json files and ROOT/cooperative-split-data.json. Ids: vehicle id = 10000 + pair index,
infra id = pair index + 3 * batch (consecutive in time within a batch, gaps between batches), so the
two number spaces never give a pair equal ids.
"""
from __future__ import annotations

import json
import multiprocessing as mp
import sys
import time
from dataclasses import dataclass
from pathlib import Path

import cv2
import numpy as np

from emiff_core.geometry.boxes import corners_dair
from emiff_core.geometry.transforms import inv_T, transform_points
from replay.synthetic import quirks
from replay.synthetic.labels import boxes_in, coop_label, single_label, view_stats
from replay.synthetic.pcd import INFRA_BEAMS_DEG, VEHICLE_BEAMS_DEG, cast, sweep_boxes, write_pcd
from replay.synthetic.render import render_view, view
from replay.synthetic.scene import Scene, build_scene

VEH, INF = "vehicle-side", "infrastructure-side"
VEH_ID_OFFSET, INF_BATCH_GAP = 10000, 3
JPEG_QUALITY = 92
SPLIT_FRACTIONS = (0.7, 0.2, 0.1)   # train / val / test, by batch
VEH_DIRS = ("image", "velodyne", "calib/camera_intrinsic", "calib/lidar_to_camera", "calib/lidar_to_novatel",
            "calib/novatel_to_world", "label/camera", "label/lidar")
INF_DIRS = ("image", "velodyne", "calib/camera_intrinsic", "calib/virtuallidar_to_camera",
            "calib/virtuallidar_to_world", "label/camera", "label/virtuallidar")


@dataclass(frozen=True)
class Plan:
    """What to generate: scene s has frames[s] pairs starting at global pair index starts[s]."""
    seed: int
    width: int
    height: int
    frames: tuple[int, ...]
    release_quirks: bool = False     # write the released files' forms (quirks.py), not the clean ones

    @property
    def starts(self) -> tuple[int, ...]:
        return tuple(int(x) for x in np.concatenate([[0], np.cumsum(self.frames)[:-1]]))

    def ids(self, s: int) -> tuple[list[str], list[str]]:
        g = range(self.starts[s], self.starts[s] + self.frames[s])
        return [f"{VEH_ID_OFFSET + i:06d}" for i in g], [f"{i + INF_BATCH_GAP * s:06d}" for i in g]


def make_plan(pairs: int, seed: int, width: int, height: int, frames_per_scene: int,
              release_quirks: bool = False) -> Plan:
    if pairs < 1 or frames_per_scene < 1:
        raise ValueError(f"--pairs {pairs} and --frames-per-scene {frames_per_scene} must be >= 1")
    n_full, rest = divmod(pairs, frames_per_scene)
    plan = Plan(seed, width, height, (frames_per_scene,) * n_full + ((rest,) if rest else ()), release_quirks)
    last_inf = plan.starts[-1] + plan.frames[-1] - 1 + INF_BATCH_GAP * (len(plan.frames) - 1)
    if VEH_ID_OFFSET + pairs - 1 > 999_999 or last_inf > 999_999:
        raise ValueError(f"--pairs {pairs}: ids would exceed 6 digits; use fewer pairs or more frames per scene")
    return plan


def _num(x: float, nd: int) -> float:
    return round(float(x), nd)


def _rt(T: np.ndarray) -> dict:
    """rotation 3x3 nested, translation 3x1 nested (docs/architecture.md#the-dair-v2x-c-folder)."""
    return {"rotation": [[_num(v, 10) for v in row] for row in T[:3, :3]],
            "translation": [[_num(v, 6)] for v in T[:3, 3]]}


def _dump(path: Path, obj) -> None:
    path.write_text(json.dumps(obj), encoding="utf-8")


def _jpeg(path: Path, img: np.ndarray) -> None:
    ok, buf = cv2.imencode(".jpg", img, [cv2.IMWRITE_JPEG_QUALITY, JPEG_QUALITY])
    if not ok:
        raise RuntimeError(f"JPEG encoding failed for {path}")
    path.write_bytes(buf.tobytes())


def _stats_of(scene: Scene, k: int, side: str, cars: list[int], t_s: float, ids: np.ndarray) -> dict:
    """car index -> 2D stats in that view at time t (None where the projection misses the image)."""
    cam, T_cam_L, _ = view(scene, k, side)
    counts = np.bincount(ids.ravel(), minlength=len(scene.cars) + 1)
    boxes = scene.boxes_L(t_s)
    out = {}
    for i in cars:
        c_cam = transform_points(T_cam_L, corners_dair(boxes[i])[0])
        out[i] = view_stats(c_cam, cam.K, cam.width, cam.height, int(counts[i + 1]))
    return out


def _vehicle_files(root: Path, scene: Scene, k: int, vid: str, ids: np.ndarray, release: bool) -> None:
    """Calibration, single-side labels and point cloud of vehicle frame k."""
    side = root / VEH
    t_img, t_pcd = scene.t_s(scene.veh_image_us[k]), scene.t_s(scene.veh_pcd_us[k])
    T_L_lidar = scene.T_L_lidar(t_img)
    T_world_novatel = scene.T_world_L @ T_L_lidar @ inv_T(scene.T_novatel_lidar)
    T_cam_lidar = inv_T(scene.T_lidar_vcam)
    cam = scene.veh_cam
    _dump(side / f"calib/camera_intrinsic/{vid}.json", {"cam_K": [_num(v, 6) for v in cam.K.ravel()],
                                                         "cam_D": [_num(v, 6) for v in cam.D]})
    _dump(side / f"calib/lidar_to_camera/{vid}.json", _rt(T_cam_lidar))
    l2n = _rt(scene.T_novatel_lidar)
    _dump(side / f"calib/lidar_to_novatel/{vid}.json", quirks.lidar_to_novatel(l2n) if release else {"transform": l2n})
    _dump(side / f"calib/novatel_to_world/{vid}.json", _rt(T_world_novatel))
    # label/camera: cars whose box projects into the image, at the image time (docs/architecture.md#the-dair-v2x-c-folder)
    others = list(range(1, len(scene.cars)))
    stats = _stats_of(scene, k, "vehicle", others, t_img, ids)
    seen = [i for i in others if stats[i] is not None and np.hypot(*scene.cars_in_lidar(k)[i, :2]) < 150]
    b = boxes_in(inv_T(T_L_lidar), scene.boxes_L(t_img))
    labels = [single_label(scene.cars[i].kind, b[i], stats[i], T_cam_lidar) for i in seen]
    if release:    # about 1 object in 9 is 2D-only (3d_dimensions int 0), as released
        labels = [quirks.two_d_only(lab) if n % 9 == 4 else lab for n, lab in enumerate(labels)]
    _dump(side / f"label/camera/{vid}.json", labels)
    # label/lidar: all cars around the vehicle at the point-cloud time, in that sweep's LiDAR frame; the
    # margin over scene.labelled's range keeps every cooperative object in it despite tens of ms of motion
    T_L_lidar_p = scene.T_L_lidar(t_pcd)
    b = boxes_in(inv_T(T_L_lidar_p), scene.boxes_L(t_pcd))
    near = [i for i in others if abs(b[i, 0]) <= 125 and abs(b[i, 1]) <= 65]
    _dump(side / f"label/lidar/{vid}.json",
          [single_label(scene.cars[i].kind, b[i], stats[i] if stats.get(i) else None, T_cam_lidar) for i in near])
    rng = np.random.default_rng([scene.seed, 5, scene.index, k])
    write_pcd(side / f"velodyne/{vid}.pcd", cast(T_L_lidar_p, sweep_boxes(scene.cars, t_pcd, True), VEHICLE_BEAMS_DEG, rng))


def _infra_files(root: Path, scene: Scene, k: int, iid: str, ids: np.ndarray, release: bool) -> None:
    """Calibration (true pose minus the system error offset, docs/architecture.md#frames-and-calibration), labels and point cloud of infra frame k."""
    side = root / INF
    t_img, t_pcd = scene.t_s(scene.inf_image_us[k]), scene.t_s(scene.inf_pcd_us[k])
    cam, delta = scene.inf_cam, scene.deltas[k]
    T_cam_vl = inv_T(scene.T_vlidar_icam)
    T_world_vl = scene.T_world_L @ scene.T_L_vlidar
    written = _rt(T_world_vl)
    dx, dy = delta if delta is not None else (0.0, 0.0)
    written["translation"][0][0] = _num(T_world_vl[0, 3] - dx, 6)
    written["translation"][1][0] = _num(T_world_vl[1, 3] - dy, 6)
    written["relative_error"] = {"delta_x": "" if delta is None else dx, "delta_y": "" if delta is None else dy}
    intrinsic = {"cam_K": [_num(v, 6) for v in cam.K.ravel()], "cam_D": [_num(v, 6) for v in cam.D]}
    v2c = _rt(T_cam_vl)
    if release:    # non-rigid virtuallidar_to_camera and a CameraInfo dump, same projection (quirks.py)
        v2c, K_written = quirks.infra_camera(v2c, cam.K)
        intrinsic = quirks.camera_info_dump(K_written, cam.D, cam.width, cam.height, f"172_18_8_{scene.intersection}")
    _dump(side / f"calib/camera_intrinsic/{iid}.json", intrinsic)
    _dump(side / f"calib/virtuallidar_to_camera/{iid}.json", v2c)
    _dump(side / f"calib/virtuallidar_to_world/{iid}.json", written)
    cars = list(range(len(scene.cars)))      # the ego vehicle is a car on the road for the infrastructure
    stats = _stats_of(scene, k, "infra", cars, t_img, ids)
    T_vl_L = inv_T(scene.T_L_vlidar)
    b = boxes_in(T_vl_L, scene.boxes_L(t_img))
    seen = [i for i in cars if stats[i] is not None and np.hypot(*b[i, :2]) < 150]
    form = (lambda lab, i: quirks.infra_single_label(lab, stats[i] is not None)) if release else (lambda lab, i: lab)
    _dump(side / f"label/camera/{iid}.json",
          [form(single_label(scene.cars[i].kind, b[i], stats[i], T_cam_vl), i) for i in seen])
    b = boxes_in(T_vl_L, scene.boxes_L(t_pcd))
    near = [i for i in cars if np.hypot(*b[i, :2]) <= 120]
    _dump(side / f"label/virtuallidar/{iid}.json",
          [form(single_label(scene.cars[i].kind, b[i], stats[i], T_cam_vl), i) for i in near])
    rng = np.random.default_rng([scene.seed, 6, scene.index, k])
    write_pcd(side / f"velodyne/{iid}.pcd", cast(scene.T_L_vlidar, sweep_boxes(scene.cars, t_pcd, False), INFRA_BEAMS_DEG, rng))


def _coop_labels(scene: Scene, k: int, ids: np.ndarray, release: bool) -> list[dict]:
    """cooperative/label_world: boxes at the vehicle image time, in scene.labelled(k) order."""
    t = scene.t_s(scene.veh_image_us[k])
    cars = scene.labelled(k)
    stats = _stats_of(scene, k, "vehicle", cars, t, ids)
    T_cam_L = view(scene, k, "vehicle")[1]
    boxes = scene.boxes_L(t)
    labels = [coop_label(scene.cars[i].kind, boxes[i], scene.T_world_L, stats[i], T_cam_L, scene.deltas[k]) for i in cars]
    if release:
        labels = [quirks.label_world_item(lab, stats[i] is not None) for lab, i in zip(labels, cars)]
    return labels


def _infos(scene: Scene, k: int, vid: str, iid: str, vids: list[str], iids: list[str],
           release: bool) -> tuple[dict, dict, dict]:
    """The data_info entries of pair k (docs/architecture.md#the-dair-v2x-c-folder): every value a string, paths relative to the side folder."""
    common = {"batch_id": str(scene.index), "intersection_loc": f"yizhuang{scene.intersection + 1:02d}"}
    veh = {"image_path": f"image/{vid}.jpg", "image_timestamp": str(int(scene.veh_image_us[k])),
           "pointcloud_path": f"velodyne/{vid}.pcd", "pointcloud_timestamp": str(int(scene.veh_pcd_us[k])),
           "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{vid}.json",
           "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{vid}.json",
           "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{vid}.json",
           "calib_novatel_to_world_path": f"calib/novatel_to_world/{vid}.json",
           "label_camera_std_path": f"label/camera/{vid}.json", "label_lidar_std_path": f"label/lidar/{vid}.json",
           **common, "batch_start_id": vids[0], "batch_end_id": vids[-1]}
    inf = {"image_path": f"image/{iid}.jpg", "image_timestamp": str(int(scene.inf_image_us[k])),
           "pointcloud_path": f"velodyne/{iid}.pcd", "pointcloud_timestamp": str(int(scene.inf_pcd_us[k])),
           "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{iid}.json",
           "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{iid}.json",
           "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{iid}.json",
           "label_camera_std_path": f"label/camera/{iid}.json", "label_lidar_std_path": f"label/virtuallidar/{iid}.json",
           **common, "batch_start_id": iids[0], "batch_end_id": iids[-1]}
    if release:    # both batch-key forms on the infra side, flat infra ids on the vehicle side (quirks.py)
        inf_keys, veh_keys = quirks.batch_keys(iids)
        inf = {k2: v for k2, v in inf.items() if not k2.startswith("batch_") or k2 == "batch_id"} | inf_keys \
            | quirks.infra_device_keys(scene.intersection)
        veh = {k2: v for k2, v in veh.items() if not k2.startswith("batch_") or k2 == "batch_id"} | veh_keys
        veh = dict(reversed(list(veh.items())))     # key order varies in the released files
    d = scene.deltas[k]
    coop = {"infrastructure_image_path": f"{INF}/image/{iid}.jpg", "infrastructure_pointcloud_path": f"{INF}/velodyne/{iid}.pcd",
            "vehicle_image_path": f"{VEH}/image/{vid}.jpg", "vehicle_pointcloud_path": f"{VEH}/velodyne/{vid}.pcd",
            "cooperative_label_path": f"cooperative/label_world/{vid}.json",
            "system_error_offset": quirks.offset(d) if release else "" if d is None else {"delta_x": d[0], "delta_y": d[1]}}
    return veh, inf, coop


def write_scene(root: Path, plan: Plan, s: int) -> list[tuple[dict, dict, dict]]:
    """Render and write every file of scene s; returns its (vehicle, infra, cooperative) data_info entries."""
    cv2.setNumThreads(1)    # one scene per process; keeps workers from oversubscribing the cores
    scene = build_scene(plan.seed, s, plan.frames[s], plan.width, plan.height)
    vids, iids = plan.ids(s)
    out = []
    for k, (vid, iid) in enumerate(zip(vids, iids)):
        img_v, ids_v = render_view(scene, k, "vehicle")
        img_i, ids_i = render_view(scene, k, "infra")
        _jpeg(root / VEH / f"image/{vid}.jpg", img_v)
        _jpeg(root / INF / f"image/{iid}.jpg", img_i)
        _vehicle_files(root, scene, k, vid, ids_v, plan.release_quirks)
        _infra_files(root, scene, k, iid, ids_i, plan.release_quirks)
        _dump(root / f"cooperative/label_world/{vid}.json", _coop_labels(scene, k, ids_v, plan.release_quirks))
        out.append(_infos(scene, k, vid, iid, vids, iids, plan.release_quirks))
    return out


def make_dirs(root: Path) -> None:
    for d in VEH_DIRS:
        (root / VEH / d).mkdir(parents=True, exist_ok=True)
    for d in INF_DIRS:
        (root / INF / d).mkdir(parents=True, exist_ok=True)
    (root / "cooperative/label_world").mkdir(parents=True, exist_ok=True)


def split_batches(n_scenes: int, seed: int) -> dict[str, list[int]]:
    """Batches -> train/val/test (70/20/10 %, by batch so no scene is in two splits, docs/architecture.md#the-dair-v2x-c-folder)."""
    perm = [int(i) for i in np.random.default_rng([seed, 4]).permutation(n_scenes)]
    n_val = max(1, round(SPLIT_FRACTIONS[1] * n_scenes)) if n_scenes >= 2 else 0
    n_test = round(SPLIT_FRACTIONS[2] * n_scenes) if n_scenes >= 3 else 0
    n_train = n_scenes - n_val - n_test
    return {"train": sorted(perm[:n_train]), "val": sorted(perm[n_train:n_train + n_val]),
            "test": sorted(perm[n_train + n_val:])}


def write_split(root: Path, plan: Plan) -> None:
    """ROOT/cooperative-split-data.json shaped like the official file: four keys, each {train, val, test}."""
    split = {k: {} for k in ("batch_split", "vehicle_split", "infrastructure_split", "cooperative_split")}
    for name, scenes in split_batches(len(plan.frames), plan.seed).items():
        vids = [v for s in scenes for v in plan.ids(s)[0]]
        split["batch_split"][name] = [str(s) for s in scenes]
        split["vehicle_split"][name] = vids
        split["infrastructure_split"][name] = [i for s in scenes for i in plan.ids(s)[1]]
        split["cooperative_split"][name] = list(vids)
    _dump(root / "cooperative-split-data.json", split)


def _run(args: tuple[str, Plan, int]) -> tuple[int, list]:
    root, plan, s = args
    return s, write_scene(Path(root), plan, s)


def write_dataset(root: Path, plan: Plan, workers: int = 1, progress=sys.stderr) -> None:
    """Write the whole data set into `root` (an empty or new folder; cli.py makes it atomic)."""
    make_dirs(root)
    t0, done, results = time.monotonic(), 0, {}
    jobs = [(str(root), plan, s) for s in range(len(plan.frames))]
    pool = mp.get_context("spawn").Pool(workers) if workers > 1 and len(jobs) > 1 else None
    try:
        for s, entries in (pool.imap_unordered(_run, jobs) if pool else map(_run, jobs)):
            results[s] = entries
            done += len(entries)
            if progress is not None:
                rate = done / max(time.monotonic() - t0, 1e-9)
                print(f"emiff sample: scene {len(results)}/{len(jobs)}, {done}/{sum(plan.frames)} pairs, "
                      f"{rate:.2f} pairs/s", file=progress, flush=True)
    finally:
        if pool is not None:
            pool.terminate()
            pool.join()
    entries = [e for s in range(len(jobs)) for e in results[s]]
    _dump(root / VEH / "data_info.json", [e[0] for e in entries])
    _dump(root / INF / "data_info.json", [e[1] for e in entries])
    coop = [c for s in range(len(jobs)) for c in (quirks.repeat_a_vehicle_frame(results[s]) if plan.release_quirks
                                                  else [e[2] for e in results[s]])]
    _dump(root / "cooperative/data_info.json", coop)
    write_split(root, plan)
