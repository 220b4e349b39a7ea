"""The DAIR-V2X-C (VIC3D) cooperative reader: one PairSample per `cooperative/data_info.json` entry.

Layout and schemas: docs/architecture.md#the-dair-v2x-c-folder; frames and the system error offset: docs/architecture.md#frames-and-calibration and docs/architecture.md#topics-frames-and-stamps;
splits: docs/architecture.md#the-dair-v2x-c-folder; ground truth: docs/evaluation.md#ground-truth-per-frame; VIC-Async-k: docs/dataset.md#vic-async-k-which-batch-range. Poses (T_a_b maps b -> a, transforms.py):

  T_world_vehicle_lidar = novatel_to_world ∘ lidar_to_novatel
  T_world_vehicle_cam   = T_world_vehicle_lidar ∘ inv(lidar_to_camera)
  T_world_infra_cam     = T'_world_infra_vlidar ∘ inv(virtuallidar_to_camera),
      T' = virtuallidar_to_world with [delta_x, delta_y, 0] added to its translation in `world`; the deltas
      are that infra frame's `relative_error` ("" -> 0), or the pair's `system_error_offset` where the
      file has no `relative_error` (as Coord_transformation and EMIFF's world2inf_lidar do).

Every calibration matrix is kept exactly as released (float64) and used as a general affine map
(parse.affine(), transforms.inv_T is a true inverse): the released infrastructure virtuallidar_to_camera
is not a rotation (det ~0.81) and still projects the labels correctly. A singular, non-finite or
reflecting matrix is a one-line DatasetError. One vehicle frame in two cooperative pairs: the first pair
in data_info order is kept, the others are counted in one warning (docs/dataset.md). Reading never
writes anything. Derived calibration is memoised by file path, so loading the 9k pairs of a full release
reads each file once.
"""
from __future__ import annotations

import logging
from pathlib import Path
from typing import Callable

import numpy as np

from emiff_core.data.errors import DatasetError
from emiff_core.data.jpeg import jpeg_size
from emiff_core.data.parse import (affine, describe, field, flat, frame_id, matrices, matrix, number,
                                   number_or_zero, read_json_dict, read_json_list, stamp_us, text)
from emiff_core.data.splits import cooperative_split_ids, resolve_split_file
from emiff_core.data.types import CameraCalib, PairSample
from emiff_core.geometry.boxes import boxes_from_dair_corners
from emiff_core.geometry.transforms import inv_T, transform_points

VEHICLE, INFRA, COOP = "vehicle-side", "infrastructure-side", "cooperative"
CAR_TYPES = frozenset({"car", "van", "truck", "bus"})   # the car superclass (docs/evaluation.md#ground-truth-per-frame, any case)

_log = logging.getLogger(__name__)


def load_pairs(root: Path | str, split: str = "all", split_file: Path | str | None = None,
               async_k: int = 0, limit: int | None = None) -> list[PairSample]:
    """Read the pairs of a DAIR-V2X-C folder in cooperative data_info order.

    split: "all" (no split file needed) or a key of `cooperative_split` (train/val/test/test_A), selected by
      vehicle id; the split file is `split_file`, else ROOT/cooperative-split-data.json, else the bundled copy.
    async_k: VIC-Async-k (docs/dataset.md): infra frame i -> i-k; a pair is dropped when i-k is before the
      start of the batch range holding i or missing from the infra data_info (counted in the log).
    A vehicle frame listed in several cooperative pairs keeps its first pair (one warning with the count).
    limit: keep the first `limit` pairs after the split and async filters.
    Raises DatasetError (one line: file, field, expected, got) on any missing or malformed input.
    """
    if isinstance(async_k, bool) or not isinstance(async_k, int) or async_k < 0:
        raise ValueError(f"async_k must be an integer >= 0, got {async_k!r}")
    if limit is not None and (isinstance(limit, bool) or not isinstance(limit, int) or limit < 0):
        raise ValueError(f"limit must be None or an integer >= 0, got {limit!r}")
    reader = _Reader(Path(root).absolute())
    wanted = None if split == "all" else cooperative_split_ids(resolve_split_file(root, split_file), split)
    coop_path = reader.coop_info_path
    plans, dropped, seen, repeated = [], 0, set(), 0
    for n, entry in enumerate(reader.coop_entries()):
        if limit is not None and len(plans) >= limit:
            break
        where = f"[{n}]."
        vid = frame_id(field(entry, "vehicle_image_path", coop_path, where), coop_path, where + "vehicle_image_path")
        if wanted is not None and vid not in wanted:
            continue
        if vid in seen:      # results and GT are keyed by vehicle frame: one pair per vehicle frame
            repeated += 1
            continue
        seen.add(vid)
        iid = frame_id(field(entry, "infrastructure_image_path", coop_path, where), coop_path,
                       where + "infrastructure_image_path")
        used = reader.async_infra_id(iid, async_k, where + "infrastructure_image_path")
        if used is None:
            dropped += 1
            continue
        plans.append((where, entry, vid, iid, used))
    if repeated:
        _log.warning("%s: %d cooperative pairs repeat a vehicle frame of an earlier pair; kept the first pair "
                     "of each vehicle frame (data_info order)", coop_path, repeated)
    if dropped:
        _log.info("VIC-Async-%d: dropped %d pairs (earlier infra frame before its batch start or missing)",
                  async_k, dropped)
    return [reader.pair(*plan) for plan in plans]


class _Reader:
    """The files of one DAIR-V2X-C root, with per-path memos of what was derived from them."""

    def __init__(self, root: Path):
        self.root = root
        self.real_root = root.resolve()
        self.coop_info_path = root / COOP / "data_info.json"
        self._side_dir = {side: root / side for side in (VEHICLE, INFRA)}
        self._side_info = {side: d / "data_info.json" for side, d in self._side_dir.items()}
        self._index: dict[str, dict[str, tuple[int, dict]]] = {}
        self._memo: dict[tuple[str, Path], object] = {}

    # ---- data_info -------------------------------------------------------------------------------
    def coop_entries(self) -> list:
        return read_json_list(self.coop_info_path, "the DAIR-V2X-C layout, docs/architecture.md#the-dair-v2x-c-folder")

    def side_index(self, side: str) -> dict[str, tuple[int, dict]]:
        """Frame id (image_path[-10:-4]) -> (position, entry) of one side's data_info."""
        if side not in self._index:
            path = self._side_info[side]
            index: dict[str, tuple[int, dict]] = {}
            for n, entry in enumerate(read_json_list(path, "the DAIR-V2X-C layout, docs/architecture.md#the-dair-v2x-c-folder")):
                fid = frame_id(field(entry, "image_path", path, f"[{n}]."), path, f"[{n}].image_path")
                if fid in index:
                    raise DatasetError(path, f"[{n}].image_path", "each frame id once",
                                       f"{fid} again (first at [{index[fid][0]}])")
                index[fid] = (n, entry)
            self._index[side] = index
        return self._index[side]

    def side_entry(self, side: str, fid: str, origin_field: str) -> tuple[str, dict]:
        """('[n].', entry) of frame `fid`; the cooperative data_info field that named it is blamed if absent."""
        index = self.side_index(side)
        if fid not in index:
            raise DatasetError(self.coop_info_path, origin_field, f"an id listed in {side}/data_info.json", fid)
        n, entry = index[fid]
        return f"[{n}].", entry

    def side_file(self, side: str, entry: dict, where: str, key: str) -> tuple[Path, str]:
        """(absolute path, who named it) of a file that a side's data_info entry points to."""
        info = self._side_info[side]
        rel = text(field(entry, key, info, where), info, where + key)
        if not rel or rel.startswith(("/", "\\")) or ".." in rel.replace("\\", "/").split("/"):
            raise DatasetError(info, where + key, "a relative path inside the side folder", describe(rel))
        path = self._side_dir[side] / rel
        real = path.resolve()
        if not real.is_relative_to(self.real_root):    # a symlink that leaves the dataset: a local file would leak
            raise DatasetError(info, where + key, f"a file inside the dataset root {self.real_root}",
                               f"{rel} -> {real}")
        return path, f"{info.name} {where}{key}"

    # ---- VIC-Async-k (docs/dataset.md#vic-async-k-which-batch-range) -------------------------------------------------------------------
    def async_infra_id(self, iid: str, k: int, origin_field: str) -> str | None:
        """The infra id to use for sync infra frame `iid`, or None when the pair is dropped."""
        if k == 0:
            return iid
        where, entry = self.side_entry(INFRA, iid, origin_field)
        prev = int(iid) - k
        if prev < self._batch_start(entry, where, int(iid)):
            return None
        prev_id = f"{prev:06d}"
        return prev_id if prev_id in self.side_index(INFRA) else None

    def _batch_start(self, entry: dict, where: str, i: int) -> int:
        """Start of the `valid_batch_splits` range holding i where the entry has that key, else the flat
        `batch_start_id` (what the toolkit reads). Released entries carry both and they disagree: the flat
        range is wider and names ids that do not exist, the valid range is the run of consecutive frames
        that i belongs to, so it wins (docs/dataset.md)."""
        info = self._side_info[INFRA]
        if "valid_batch_splits" not in entry:
            return int(number(field(entry, "batch_start_id", info, where), info, where + "batch_start_id"))
        ranges = entry["valid_batch_splits"]
        if not isinstance(ranges, list):
            raise DatasetError(info, where + "valid_batch_splits", "a list of {batch_start_id, batch_end_id}",
                               describe(ranges))
        seen = []
        for m, r in enumerate(ranges):
            p = f"{where}valid_batch_splits[{m}]."
            start = int(number(field(r, "batch_start_id", info, p), info, p + "batch_start_id"))
            end = int(number(field(r, "batch_end_id", info, p), info, p + "batch_end_id"))
            if start <= i <= end:
                return start
            seen.append(f"{start}-{end}")
        raise DatasetError(info, where + "valid_batch_splits", f"a range holding frame {i:06d}", ", ".join(seen) or "[]")

    # ---- calibration -----------------------------------------------------------------------------
    def _cached(self, kind: str, path: Path, build: Callable[[], object]) -> object:
        key = (kind, path)
        if key not in self._memo:
            self._memo[key] = build()
        return self._memo[key]

    def _calib_file(self, side: str, entry: dict, where: str, key: str) -> np.ndarray:
        """(4,4) of a {rotation, translation} file as released; lidar_to_novatel nests them under `transform`
        beside `header`, `frame` and `child_frame_id`, which are not read."""
        path, origin = self.side_file(side, entry, where, key)

        def build() -> np.ndarray:
            obj = read_json_dict(path, origin)
            if key == "calib_lidar_to_novatel_path" and "transform" in obj:
                return affine(obj["transform"], path, "transform.")
            return affine(obj, path)
        return self._cached("affine", path, build)

    def _intrinsics(self, side: str, entry: dict, where: str) -> tuple[np.ndarray, np.ndarray, tuple | None]:
        """(K (3,3), D (5,), (width, height) if the file states them else None).

        The released infrastructure file is a whole ROS CameraInfo dump (`P`, `R`, `roi`, `header`, ...):
        only `cam_K`, `cam_D` and the size are read; its `P` differs from `cam_K` and is not used."""
        path, origin = self.side_file(side, entry, where, "calib_camera_intrinsic_path")

        def build():
            obj = read_json_dict(path, origin)
            raw_K = field(obj, "cam_K", path)
            nested = isinstance(raw_K, list) and bool(raw_K) and isinstance(raw_K[0], list)
            # released form: 9 floats, row-major (docs/architecture.md#the-dair-v2x-c-folder); a nested 3x3 is accepted too
            K = matrix(raw_K, 3, 3, path, "cam_K") if nested else flat(raw_K, 9, path, "cam_K").reshape(3, 3)
            D = flat(field(obj, "cam_D", path), 5, path, "cam_D")
            size = None
            if "width" in obj and "height" in obj:
                size = tuple(_positive_int(obj[k], path, k) for k in ("width", "height"))
            return K, D, size
        return self._cached("intrinsic", path, build)

    def _camera(self, side: str, entry: dict, where: str, T_world_cam: np.ndarray) -> tuple[CameraCalib, Path]:
        K, D, size = self._intrinsics(side, entry, where)
        image, origin = self.side_file(side, entry, where, "image_path")
        header_size = jpeg_size(image, origin)     # always: the SOF header, no decode (a random file fails)
        size = header_size if size is None else size
        # K and D are memoised per file and shared by pairs: hand each pair its own copy
        return CameraCalib(K=K.copy(), D=D.copy(), width=size[0], height=size[1], T_world_cam=T_world_cam), image

    def _stamp(self, side: str, entry: dict, where: str) -> int:
        info = self._side_info[side]
        return stamp_us(field(entry, "image_timestamp", info, where), info, where + "image_timestamp")

    def vehicle(self, vid: str, origin_field: str):
        """(camera, T_world_vehicle_lidar (4,4), image path, image stamp us) of vehicle frame `vid`."""
        where, e = self.side_entry(VEHICLE, vid, origin_field)
        T_world_novatel = self._calib_file(VEHICLE, e, where, "calib_novatel_to_world_path")
        T_novatel_lidar = self._calib_file(VEHICLE, e, where, "calib_lidar_to_novatel_path")
        T_cam_lidar = self._calib_file(VEHICLE, e, where, "calib_lidar_to_camera_path")
        T_world_lidar = T_world_novatel @ T_novatel_lidar
        cam, image = self._camera(VEHICLE, e, where, T_world_lidar @ inv_T(T_cam_lidar))
        return cam, T_world_lidar, image, self._stamp(VEHICLE, e, where)

    def infra(self, iid: str, origin_field: str, pair_offset: Callable[[], tuple[float, float]]):
        """(camera, (delta_x, delta_y) applied, image path, image stamp us) of infra frame `iid`."""
        where, e = self.side_entry(INFRA, iid, origin_field)
        T_cam_vlidar = self._calib_file(INFRA, e, where, "calib_virtuallidar_to_camera_path")
        path, origin = self.side_file(INFRA, e, where, "calib_virtuallidar_to_world_path")

        def build():
            obj = read_json_dict(path, origin)
            delta = _offset(obj["relative_error"], path, "relative_error") if "relative_error" in obj else None
            return affine(obj, path), delta
        T_world_vlidar, delta = self._cached("v2w", path, build)
        if delta is None:    # no relative_error in this release: the pair's system_error_offset (docs/architecture.md#frames-and-calibration)
            delta = pair_offset()
        T = T_world_vlidar.copy()
        T[:2, 3] += delta    # the offset lives in `world`, added to the infra -> world translation (docs/architecture.md#frames-and-calibration)
        cam, image = self._camera(INFRA, e, where, T @ inv_T(T_cam_vlidar))
        return cam, delta, image, self._stamp(INFRA, e, where)

    # ---- labels (docs/evaluation.md#ground-truth-per-frame) ----------------------------------------------------------------------
    def labels(self, entry: dict, where: str, T_world_lidar: np.ndarray):
        """(corners_world (N,8,3), boxes (N,7) in vehicle_lidar, types) of the car superclass."""
        info = self.coop_info_path
        rel = text(field(entry, "cooperative_label_path", info, where), info, where + "cooperative_label_path")
        if not rel or rel.startswith(("/", "\\")) or ".." in rel.replace("\\", "/").split("/"):
            raise DatasetError(info, where + "cooperative_label_path", "a relative path inside the root", describe(rel))
        path = self.root / rel
        points, names, types = [], [], []
        for n, item in enumerate(read_json_list(path, f"{info.name} {where}cooperative_label_path")):
            p = f"[{n}]."
            kind = text(field(item, "type", path, p), path, p + "type")
            if kind.lower() not in CAR_TYPES:
                continue
            dims = field(item, "3d_dimensions", path, p)
            # l, w or h == 0 marks an unusable box; only world_8_points carries valid 3D (docs/architecture.md#the-dair-v2x-c-folder, docs/evaluation.md#ground-truth-per-frame)
            if any(number(field(dims, k, path, p + "3d_dimensions."), path, f"{p}3d_dimensions.{k}") == 0
                   for k in ("l", "w", "h")):
                continue
            points.append(field(item, "world_8_points", path, p))
            names.append(p + "world_8_points")
            types.append(kind)
        corners_world = matrices(points, 8, 3, path, names)                           # (N, 8, 3)
        boxes = boxes_from_dair_corners(transform_points(inv_T(T_world_lidar), corners_world))  # (N, 7)
        return corners_world, boxes, tuple(types)

    # ---- one pair --------------------------------------------------------------------------------
    def pair(self, where: str, entry: dict, vid: str, sync_iid: str, iid: str) -> PairSample:
        info = self.coop_info_path
        vcam, T_world_lidar, vimage, vstamp = self.vehicle(vid, where + "vehicle_image_path")

        def pair_offset() -> tuple[float, float]:   # read only where the infra file has no relative_error
            return _offset(field(entry, "system_error_offset", info, where), info, where + "system_error_offset")
        icam, delta, iimage, istamp = self.infra(iid, where + "infrastructure_image_path", pair_offset)
        time_diff_ms = 0.0
        if iid != sync_iid:   # VIC-Async-k: stamps are µs, time_diff in ms (docs/dataset.md#vic-async-k-which-batch-range)
            sync_where, sync_entry = self.side_entry(INFRA, sync_iid, where + "infrastructure_image_path")
            time_diff_ms = (self._stamp(INFRA, sync_entry, sync_where) - istamp) / 1000.0
        corners_world, boxes, types = self.labels(entry, where, T_world_lidar)
        return PairSample(
            vehicle_id=vid, infra_id=iid, vehicle_image=vimage, infra_image=iimage,
            vehicle_stamp_us=vstamp, infra_stamp_us=istamp, vehicle_cam=vcam, infra_cam=icam,
            T_world_vehicle_lidar=T_world_lidar, system_error_offset=(float(delta[0]), float(delta[1])),
            gt_corners_world=corners_world, gt_boxes=boxes, gt_types=types, time_diff_ms=time_diff_ms)


def _offset(value: object, path: Path, name: str) -> tuple[float, float]:
    """{"delta_x", "delta_y"} in metres, either "" -> 0; the whole field "" -> (0, 0) (docs/architecture.md#the-dair-v2x-c-folder)."""
    if isinstance(value, str) and not value.strip():
        return 0.0, 0.0
    if not isinstance(value, dict):
        raise DatasetError(path, name, 'an object {"delta_x", "delta_y"} or ""', describe(value))
    return tuple(number_or_zero(field(value, k, path, name + "."), path, f"{name}.{k}")  # type: ignore[return-value]
                 for k in ("delta_x", "delta_y"))


def _positive_int(value: object, path: Path, name: str) -> int:
    out = number(value, path, name)
    if out <= 0 or out != int(out):
        raise DatasetError(path, name, "a positive integer", describe(value))
    return int(out)
