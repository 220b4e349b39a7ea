"""Time the DAIR-V2X-C reader on a generated folder of N pairs with one file per frame, as in a release.

    .venv/bin/python bench/bench_reader.py --pairs 2000 [--boxes 10] [--keep DIR]

Prints wall and CPU seconds for load_pairs (all, and VIC-Async-1) and the time extrapolated to the 9,311 pairs of
DAIR-V2X-C. The folder is throw-away (identity-ish calibrations, 16x16 JPEGs); only the file count and
sizes matter here.
"""
from __future__ import annotations

import argparse
import json
import shutil
import tempfile
import time
from pathlib import Path

import cv2
import numpy as np

from emiff_core.data import load_pairs

_ROT = [[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]]
_RIGID = {"rotation": [[str(v) for v in r] for r in _ROT], "translation": [["0.1"], ["0.2"], ["0.3"]]}
_EYE = {"rotation": [[1, 0, 0], [0, 1, 0], [0, 0, 1]], "translation": [[2636.19], [1745.02], [21.44]]}
_INTR = {"cam_K": [2183.4, 0, 940.6, 0, 2329.3, 567.6, 0, 0, 1], "cam_D": [0, 0, 0, 0, 0]}


def _dump(path: Path, obj: object) -> None:
    path.parent.mkdir(parents=True, exist_ok=True)
    path.write_text(json.dumps(obj))


def _write(root: Path, n_pairs: int, n_boxes: int) -> None:
    jpeg = cv2.imencode(".jpg", np.zeros((16, 16, 3), np.uint8))[1].tobytes()
    label = [{"type": "Car", "3d_dimensions": {"l": "4.2", "w": "1.8", "h": "1.5"},
              "world_8_points": [[str(2600.0 + k), str(1700.0 + j), "20.0"] for k in range(2) for j in range(4)]}
             ] * n_boxes
    veh, inf, coop = [], [], []
    for n in range(n_pairs):
        fid = f"{n:06d}"
        for side, keys, entries in (("vehicle-side", ("lidar_to_camera", "lidar_to_novatel", "novatel_to_world"), veh),
                                    ("infrastructure-side", ("virtuallidar_to_camera", "virtuallidar_to_world"), inf)):
            d = root / side
            entry = {"image_path": f"image/{fid}.jpg", "image_timestamp": str(1626247179676000 + 100_000 * n),
                     "calib_camera_intrinsic_path": f"calib/camera_intrinsic/{fid}.json",
                     "batch_start_id": "0", "batch_end_id": str(n_pairs - 1)}
            _dump(d / entry["calib_camera_intrinsic_path"], _INTR)
            for key in keys:
                rel = f"calib/{key}/{fid}.json"
                entry[f"calib_{key}_path"] = rel
                body = _EYE if key.endswith("world") else _RIGID
                _dump(d / rel, {"transform": body} if key == "lidar_to_novatel" else
                      dict(body, relative_error={"delta_x": "0.1", "delta_y": ""}) if key == "virtuallidar_to_world"
                      else body)
            (d / "image").mkdir(parents=True, exist_ok=True)
            (d / entry["image_path"]).write_bytes(jpeg)
            entries.append(entry)
        _dump(root / f"cooperative/label_world/{fid}.json", label)
        coop.append({"vehicle_image_path": f"vehicle-side/image/{fid}.jpg",
                     "infrastructure_image_path": f"infrastructure-side/image/{fid}.jpg",
                     "cooperative_label_path": f"cooperative/label_world/{fid}.json", "system_error_offset": ""})
    _dump(root / "vehicle-side/data_info.json", veh)
    _dump(root / "infrastructure-side/data_info.json", inf)
    _dump(root / "cooperative/data_info.json", coop)


def main() -> None:
    ap = argparse.ArgumentParser(description=__doc__.splitlines()[0])
    ap.add_argument("--pairs", type=int, default=2000)
    ap.add_argument("--boxes", type=int, default=10, help="car labels per pair")
    ap.add_argument("--keep", type=Path, help="write the folder here and keep it")
    args = ap.parse_args()
    root = args.keep or Path(tempfile.mkdtemp(prefix="bench_reader_"))
    try:
        t0 = time.perf_counter()
        _write(root, args.pairs, args.boxes)
        print(f"wrote {args.pairs} pairs in {time.perf_counter() - t0:.1f} s ({root})")
        for k in (0, 1):
            t0, c0 = time.perf_counter(), time.process_time()
            pairs = load_pairs(root, async_k=k)
            dt, cpu = time.perf_counter() - t0, time.process_time() - c0
            print(f"load_pairs async_k={k}: {len(pairs)} pairs, {sum(len(p.gt_types) for p in pairs)} boxes "
                  f"in {dt:.2f} s wall ({cpu:.2f} s CPU) = {1e3 * dt / max(len(pairs), 1):.2f} ms/pair "
                  f"(-> {9311 * dt / max(len(pairs), 1):.1f} s for 9,311 pairs)")
    finally:
        if args.keep is None:
            shutil.rmtree(root, ignore_errors=True)


if __name__ == "__main__":
    main()
