"""A small hand-made DAIR-V2X-C folder (docs/architecture.md#the-dair-v2x-c-folder) with known poses, for the reader tests.

Three cooperative pairs, in this data_info order (deliberately not sorted):
  vehicle 000012 + infra 000205   infra 000205 has valid_batch_splits [0-50, 200-210], relative_error (1.25, -0.75);
                                   the pair's system_error_offset is ""; no labels
  vehicle 000010 + infra 000100   infra: flat batch_start_id "100", relative_error {"delta_x": "0.5", "delta_y": ""};
                                   labels Car, van, Pedestrian (dropped), TRUCK with h = 0 (dropped)
  vehicle 000011 + infra 000101   infra: no relative_error -> the pair's system_error_offset (-0.3, "0.2");
                                   labels Bus (all numbers as strings), Cyclist (dropped)
Infra 000204 (relative_error "" / "", in batch 200-210) exists only as the VIC-Async-1 partner of 000205, and
infra 000099 (batch 90-99) only so that VIC-Async must drop 000100 -> 000099 for the batch start, not for absence.
Format variants spread over the files: numbers as strings, [[x],[y],[z]] and [x,y,z] translations,
lidar_to_novatel nested under `transform` or not, width/height in some intrinsic files, mixed-case types.

Every fact measured on the released DAIR-V2X-C files (docs/dataset.md) has its variant here:
  - calibration as released: rotations written with 4 digits (not exactly orthonormal, used as they are),
    and infra 000100 and 000205 have a NON-RIGID virtuallidar_to_camera (M·R with det 0.81, |A·Aᵀ - I| 0.25,
    NON_RIGID below), of the kind the released infrastructure camera has;
  - infra 0002xx entries carry both the flat batch_start_id/batch_end_id ("000000"-"000300", wider and
    naming ids that do not exist) and valid_batch_splits; vehicle entries carry flat ids that are infra ids;
  - system_error_offset with int 0 and float deltas; relative_error with "" deltas (000204);
  - label_world: lower-case, upper-case and mixed-case types, objects without `rotation` and with string
    states/alpha (infra-derived), no per-object system_error_offset on some, a 2D-only car (int 0 dims);
  - single-side labels with string states/alpha including "3" and string 3d_location (infra label/camera),
    and 2D-only objects (vehicle label/camera); the reader does not read them, but they are there;
  - infra intrinsic files of 0002xx are a whole ROS CameraInfo dump (P != cam_K, R, roi, header, ...);
  - lidar_to_novatel with `header`, `frame` "ENU" and `child_frame_id` beside `transform`;
  - vehicle 000010 appears in a second cooperative pair (with infra 000101) after the three above: the
    reader keeps the first pair of each vehicle frame (DUPLICATE_PAIR).
Point clouds are named in data_info but not written (the camera reader never opens them).

The returned Truth holds the values as written, so tests can rebuild every pose by hand.
"""
from __future__ import annotations

import json
from dataclasses import dataclass, field
from pathlib import Path

import cv2
import numpy as np

from emiff_core.geometry.boxes import corners_dair
from emiff_core.geometry.transforms import rotation_zyx

PAIRS = [("000012", "000205"), ("000010", "000100"), ("000011", "000101")]   # coop data_info order, as read
DUPLICATE_PAIR = ("000010", "000101")     # a 4th coop entry: vehicle 000010 again (dropped, one warning)
NON_RIGID = ("000100", "000205")          # infra frames whose virtuallidar_to_camera is not a rotation
# M·R is the released kind of non-rigid camera: K_released·M·R = K_true·R projects like the true camera
NON_RIGID_M = np.array([[0.9, 0.0, 0.25], [0.0, 0.9, 0.1], [0.0, 0.0, 1.0]])    # det 0.81
ASYNC_ONLY_INFRA = ("000099", "000204")
VEHICLE_SIZE = (64, 48)   # (width, height) of the vehicle JPEGs
INFRA_SIZE = (80, 40)


@dataclass
class Truth:
    """What the fixture wrote: (R (3,3) as written, t (3,)) per calibration file, K, offsets, boxes."""
    root: Path
    novatel_to_world: dict = field(default_factory=dict)    # vehicle id -> (R, t)
    lidar_to_novatel: dict = field(default_factory=dict)
    lidar_to_camera: dict = field(default_factory=dict)
    K_v: dict = field(default_factory=dict)
    virtuallidar_to_world: dict = field(default_factory=dict)  # infra id -> (R, t)
    virtuallidar_to_camera: dict = field(default_factory=dict)
    K_i: dict = field(default_factory=dict)
    delta: dict = field(default_factory=dict)                  # infra id -> (dx, dy) the reader must apply
    vehicle_stamp_us: dict = field(default_factory=dict)
    infra_stamp_us: dict = field(default_factory=dict)
    boxes: dict = field(default_factory=dict)                  # vehicle id -> (N,7) in vehicle_lidar
    types: dict = field(default_factory=dict)                  # vehicle id -> kept type strings
    corners_world: dict = field(default_factory=dict)          # vehicle id -> (N,8,3) as written


# lidar (x fwd, y left, z up) -> camera optical (x right, y down, z forward)
_LIDAR_TO_OPTICAL = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _r4(R: np.ndarray) -> np.ndarray:
    return np.round(R, 4)    # few digits: not exactly orthonormal, used as written


def _as_strings(a: np.ndarray) -> list:
    return [[repr(float(v)) for v in row] for row in np.atleast_2d(a)]


def _write_json(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj, indent=1))


def _write_jpeg(path: Path, size: tuple[int, int], seed: int) -> None:
    w, h = size
    img = np.random.default_rng(seed).integers(0, 255, (h, w, 3), dtype=np.uint8)
    ok, buf = cv2.imencode(".jpg", img)
    assert ok
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_bytes(buf.tobytes())


def _rigid_json(R: np.ndarray, t: np.ndarray, strings: bool, nested_t: bool) -> dict:
    rot = _as_strings(R) if strings else R.tolist()
    tt = [[v] for v in t.tolist()] if nested_t else t.tolist()
    if strings:
        tt = [[str(v[0])] for v in tt] if nested_t else [str(v) for v in tt]
    return {"rotation": rot, "translation": tt}


def _K(fx: float, fy: float, cx: float, cy: float) -> np.ndarray:
    return np.array([[fx, 0, cx], [0, fy, cy], [0, 0, 1.0]])


def _write_vehicle(root: Path, truth: Truth, n: int, vid: str) -> dict:
    side = root / "vehicle-side"
    R_nw = _r4(rotation_zyx(-2.6 + 0.1 * n, 0.01, -0.005))
    t_nw = np.array([2636.19 + 3.0 * n, 1745.02 - 2.0 * n, 21.44])
    R_ln = _r4(rotation_zyx(0.02, -0.01, 0.003 * n))
    t_ln = np.array([0.5, -0.1, 1.6])
    R_lc = _r4(_LIDAR_TO_OPTICAL @ rotation_zyx(0.01 * n, 0.02, 0.0))
    t_lc = np.array([0.05, -0.3, -0.2])
    K = _K(2183.4, 2329.3, 940.6 + n, 567.6)
    truth.novatel_to_world[vid], truth.lidar_to_novatel[vid], truth.lidar_to_camera[vid] = \
        (R_nw, t_nw), (R_ln, t_ln), (R_lc, t_lc)
    truth.K_v[vid] = K
    _write_json(side / f"calib/novatel_to_world/{vid}.json", _rigid_json(R_nw, t_nw, n == 0, True))
    l2n = _rigid_json(R_ln, t_ln, False, n != 1)
    # released form nests under `transform` (docs/architecture.md#the-dair-v2x-c-folder); vehicle 000011 uses the top-level variant
    released = {"header": {"stamp": {"secs": 0, "nsecs": 0}, "seq": 0, "frame_id": ""}, "transform": l2n,
                "frame": "ENU", "child_frame_id": "velodyne"}
    _write_json(side / f"calib/lidar_to_novatel/{vid}.json", l2n if n == 1 else released)
    _write_json(side / f"calib/lidar_to_camera/{vid}.json", _rigid_json(R_lc, t_lc, n == 0, n != 1))
    _write_json(side / f"calib/camera_intrinsic/{vid}.json",
                {"cam_K": K.reshape(-1).tolist(), "cam_D": [-0.48, 0.50, -0.001, 0.0003, 0.0]})
    _write_jpeg(side / f"image/{vid}.jpg", VEHICLE_SIZE, int(vid))
    stamp = 1626247179676000 + 100_000 * n
    truth.vehicle_stamp_us[vid] = stamp
    return {"image_path": f"image/{vid}.jpg", "image_timestamp": str(stamp),
            "pointcloud_path": f"velodyne/{vid}.pcd", "pointcloud_timestamp": str(stamp - 47_247),
            "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{vid}.json",
            "calib_lidar_to_camera_path": f"calib/lidar_to_camera/{vid}.json",
            "calib_lidar_to_novatel_path": f"calib/lidar_to_novatel/{vid}.json",
            "calib_novatel_to_world_path": f"calib/novatel_to_world/{vid}.json",
            "label_camera_std_path": f"label/camera/{vid}.json", "label_lidar_std_path": f"label/lidar/{vid}.json",
            "batch_id": "0", "intersection_loc": "", "batch_start_id": "000100", "batch_end_id": "000205"}


# infra id -> (relative_error as written or None, delta the reader must apply, stamp µs)
_INFRA = {
    "000099": ({"delta_x": 0.1, "delta_y": 0.1}, (0.1, 0.1), 1626247179500000),
    "000100": ({"delta_x": "0.5", "delta_y": ""}, (0.5, 0.0), 1626247179600000),
    "000101": (None, (0.0, 0.6600000000000001), 1626247179700000),
    "000204": ({"delta_x": "", "delta_y": ""}, (0.0, 0.0), 1626247189600000),
    "000205": ({"delta_x": 1.25, "delta_y": -0.75}, (1.25, -0.75), 1626247189699960),
}


def _write_infra(root: Path, truth: Truth, n: int, iid: str) -> dict:
    side = root / "infrastructure-side"
    rel_err, delta, stamp = _INFRA[iid]
    R_vw = _r4(rotation_zyx(2.1 + 0.05 * n, 0.0, 0.0))
    t_vw = np.array([2660.0 + n, 1730.0, 19.5])
    # camera on a pole, pitched down about 0.3 rad, looking along the virtual LiDAR's +x
    R_vc = _r4(_LIDAR_TO_OPTICAL @ rotation_zyx(0.05 * n, 0.3, 0.0).T)
    t_vc = np.array([-0.2, 1.5, 0.4])
    if iid in NON_RIGID:        # the released kind: not a rotation, still the map the labels project with
        R_vc, t_vc = NON_RIGID_M @ R_vc, NON_RIGID_M @ t_vc
    K = _K(2100.0 + 10 * n, 2300.0, 960.0, 540.0)
    truth.virtuallidar_to_world[iid], truth.virtuallidar_to_camera[iid] = (R_vw, t_vw), (R_vc, t_vc)
    truth.K_i[iid], truth.delta[iid], truth.infra_stamp_us[iid] = K, delta, stamp
    v2w = _rigid_json(R_vw, t_vw, n % 2 == 0, True)
    if rel_err is not None:
        v2w["relative_error"] = rel_err
    _write_json(side / f"calib/virtuallidar_to_world/{iid}.json", v2w)
    _write_json(side / f"calib/virtuallidar_to_camera/{iid}.json", _rigid_json(R_vc, t_vc, n == 1, n != 2))
    intrinsic = {"cam_K": [str(v) for v in K.reshape(-1)] if n == 0 else K.reshape(-1).tolist(),
                 "cam_D": ["0", "0", "0", "0", "0"]}
    if iid.startswith("0002"):      # a whole ROS CameraInfo dump with the size; others need the JPEG header
        intrinsic = _camera_info_dump(K, intrinsic["cam_D"])
    _write_json(side / f"calib/camera_intrinsic/{iid}.json", intrinsic)
    _write_json(side / f"label/camera/{iid}.json", [_infra_single_label()])
    _write_jpeg(side / f"image/{iid}.jpg", INFRA_SIZE, int(iid))
    entry = {"image_path": f"image/{iid}.jpg", "image_timestamp": str(stamp),
             "pointcloud_path": f"velodyne/{iid}.pcd", "pointcloud_timestamp": str(stamp + 20_000),
             "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{iid}.json",
             "calib_virtuallidar_to_camera_path": f"calib/virtuallidar_to_camera/{iid}.json",
             "calib_virtuallidar_to_world_path": f"calib/virtuallidar_to_world/{iid}.json",
             "label_camera_std_path": f"label/camera/{iid}.json",
             "label_lidar_std_path": f"label/virtuallidar/{iid}.json", "intersection_loc": "yizhuang09",
             "camera_ip": "172_18_8_107", "camera_id": "1", "lidar_id": "1"}      # released device keys, no `ip`
    if iid == "000099":
        entry.update(batch_id="5", batch_start_id="90", batch_end_id="99")
    elif iid.startswith("0001"):
        entry.update(batch_id="0", batch_start_id="100", batch_end_id="101")
    else:   # both forms, as released: a wide flat range and the valid ranges (the valid ones hold)
        entry.update(batch_id="1", batch_start_id="000000", batch_end_id="000300", valid_batch_splits=[{"batch_start_id": "0", "batch_end_id": "50"},
                                                       {"batch_start_id": "200", "batch_end_id": "210"}])
    return entry


def _camera_info_dump(K: np.ndarray, D: list) -> dict:
    """The released infrastructure intrinsic file: a ROS CameraInfo as JSON; P is not cam_K."""
    P = np.hstack([K * [[0.97], [0.97], [1.0]], np.zeros((3, 1))])
    return {"header": {"seq": 0, "stamp": {"secs": 1626247179, "nsecs": 0}, "frame_id": "camera"},
            "height": INFRA_SIZE[1], "width": INFRA_SIZE[0], "distortion_model": "plumb_bob",
            "cam_D": [float(v) for v in D], "cam_K": K.reshape(-1).tolist(),
            "R": np.eye(3).reshape(-1).tolist(), "P": P.reshape(-1).tolist(), "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            "serial_number": "172_18_8_107"}


def _infra_single_label() -> dict:
    """An infra label/camera object as released: string states/alpha (state "3") and string 3d_location."""
    return {"type": "Car", "truncated_state": "0", "occluded_state": "3", "alpha": "-1.36",
            "2d_box": {"xmin": 10.5, "ymin": 5.0, "xmax": 30.0, "ymax": 20.0},
            "3d_dimensions": {"h": 1.57, "w": 1.82, "l": 4.25},
            "3d_location": {"x": "27.08", "y": "4.71", "z": "-0.92"}, "rotation": -0.034}


def _label_item(kind: str, corners: np.ndarray, dims: tuple, strings: bool, infra_derived: bool = False) -> dict:
    """A label_world object. infra_derived: string states/alpha and no `rotation` (as released)."""
    l, w, h = dims
    num = (lambda v: repr(float(v))) if strings else float
    item = {"type": kind, "world_8_points": [[num(v) for v in c] for c in corners],
            "3d_dimensions": {"h": num(h), "w": num(w), "l": num(l)},
            "3d_location": {k: float(v) for k, v in zip("xyz", np.mean(corners, axis=0))}}
    if infra_derived:
        item.update(truncated_state="1", occluded_state="3", alpha="0.25")
    else:
        item.update(truncated_state=0, occluded_state=1, alpha=0.25, rotation=0.0, system_error_offset="")
    return item


def _two_d_only(kind: str) -> dict:
    """A 2D-only object: 3d_dimensions int 0 (skipped by the reader, as by the toolkit)."""
    return {"type": kind, "truncated_state": 0, "occluded_state": 0, "alpha": 0.0,
            "2d_box": {"xmin": 1.0, "ymin": 2.0, "xmax": 9.0, "ymax": 8.0},
            "3d_dimensions": {"h": 0, "w": 0, "l": 0}, "3d_location": {"x": 0, "y": 0, "z": 0},
            "world_8_points": [[0, 0, 0]] * 8, "rotation": 0}


def _write_labels(root: Path, truth: Truth, vid: str) -> None:
    """Boxes chosen in vehicle_lidar, mapped to world with the hand-built pose, written as world_8_points."""
    R_nw, t_nw = truth.novatel_to_world[vid]
    R_ln, t_ln = truth.lidar_to_novatel[vid]
    T = _T(R_nw, t_nw) @ _T(R_ln, t_ln)   # the pose the reader must rebuild: the matrices as written
    to_world = lambda c: c @ T[:3, :3].T + T[:3, 3]   # noqa: E731
    specs = {"000010": [("car", (20.0, 3.0, -0.9, 4.25, 1.82, 1.57, 0.3), True, False),
                        ("van", (35.0, -6.0, -0.7, 5.1, 2.0, 2.1, -2.5), True, False),
                        ("Pedestrian", (12.0, 2.0, -1.0, 0.6, 0.6, 1.7, 0.0), False, False),
                        ("TRUCK", (40.0, 8.0, -0.5, 8.0, 2.5, 0.0, 1.0), False, False)],
             "000011": [("Bus", (55.0, 1.0, -0.2, 11.0, 2.6, 3.2, 3.0), True, True),
                        ("Cyclist", (8.0, -3.0, -1.0, 1.8, 0.6, 1.6, 0.5), False, True)],
             "000012": []}[vid]
    items, kept, kept_corners = [], [], []
    for n, (kind, box, keep, strings) in enumerate(specs):
        b = np.array(box)
        corners = to_world(corners_dair(b[None])[0])           # (8, 3) world
        items.append(_label_item(kind, corners, tuple(b[3:6]), strings, infra_derived=n == 1))
        if keep:
            kept.append(b)
            kept_corners.append(np.array(items[-1]["world_8_points"], dtype=float))
    truth.boxes[vid] = np.array(kept).reshape(-1, 7)
    truth.types[vid] = tuple(kind for kind, _, keep, _ in specs if keep)
    truth.corners_world[vid] = np.array(kept_corners).reshape(-1, 8, 3)
    if vid == "000010":
        items.insert(1, _two_d_only("Car"))
    _write_json(root / f"cooperative/label_world/{vid}.json", items)
    _write_json(root / f"vehicle-side/label/camera/{vid}.json", [_two_d_only("Car"), _two_d_only("Trafficcone")])


def _T(R: np.ndarray, t: np.ndarray) -> np.ndarray:
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = R, t
    return T


def write_dair_fixture(root: Path, with_split_file: bool = True) -> Truth:
    """Write the folder under `root` (created) and return what was written."""
    root = Path(root)
    truth = Truth(root=root)
    vehicle_ids = sorted(v for v, _ in PAIRS)
    infra_ids = sorted([i for _, i in PAIRS] + list(ASYNC_ONLY_INFRA))
    v_entries = [_write_vehicle(root, truth, n, vid) for n, vid in enumerate(vehicle_ids)]
    i_entries = [_write_infra(root, truth, n, iid) for n, iid in enumerate(infra_ids)]
    _write_json(root / "vehicle-side/data_info.json", v_entries)
    _write_json(root / "infrastructure-side/data_info.json", i_entries[::-1])   # order must not matter
    offsets = {"000205": "", "000100": {"delta_x": 9.0, "delta_y": 9.0},   # unused: relative_error wins
               "000101": {"delta_x": 0, "delta_y": 0.6600000000000001}}     # int 0 and a float, as released
    coop = []
    for vid, iid in PAIRS + [DUPLICATE_PAIR]:
        if (vid, iid) != DUPLICATE_PAIR:       # the duplicate shares the vehicle frame's label file
            _write_labels(root, truth, vid)
        coop.append({"vehicle_image_path": f"vehicle-side/image/{vid}.jpg",
                     "vehicle_pointcloud_path": f"vehicle-side/velodyne/{vid}.pcd",
                     "infrastructure_image_path": f"infrastructure-side/image/{iid}.jpg",
                     "infrastructure_pointcloud_path": f"infrastructure-side/velodyne/{iid}.pcd",
                     "cooperative_label_path": f"cooperative/label_world/{vid}.json",
                     "system_error_offset": offsets[iid]})
    _write_json(root / "cooperative/data_info.json", coop)
    if with_split_file:   # lists sorted, unlike data_info: the reader must keep data_info order
        _write_json(root / "cooperative-split-data.json", {"cooperative_split": {
            "train": ["000010", "000012"], "val": ["000011"], "test": [], "test_A": []}})
    return truth
