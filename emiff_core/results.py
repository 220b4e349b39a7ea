"""Result files: one JSON per vehicle frame in the DAIR-V2X submission format (docs/evaluation.md#result-files;
https://github.com/AIR-THU/DAIR-V2X/blob/main/docs/eva_transmission_cost.md), named `{vehicle_id}.json`:

    {"boxes_3d": N x 8 x [x, y, z]  mmdet3d corner order, vehicle_lidar, metres,
     "labels_3d": [2, ...]          2 = the car superclass (docs/evaluation.md#classes-and-thresholds),
     "scores_3d": [...],
     "ab_cost": bytes sent for this frame (docs/evaluation.md#ab-bytes-per-frame)}

A frame with no box is written as the official models write it (docs/evaluation.md#range-buckets): one all-zero box with label 0 and
score 0. Label 0 is the pedestrian superclass, so a car evaluation ignores it, and the official tools read the
file without an empty-array special case. The reader accepts that dummy and an empty list alike and returns
what the file holds (the dummy row included; the evaluator drops it by label).

Writes are atomic (a temporary file in the same folder, then os.replace), so a reader never sees half a
file; files are mode 0644. Reading is strict: json only (no pickle/eval), every field checked, one-line ResultsError naming the
file, the field, what was expected and what was found.
"""
from __future__ import annotations

import json
import math
import os
import re
import tempfile
from pathlib import Path

import numpy as np

from emiff_core.errors import EmiffCoreError
from emiff_core.geometry.boxes import corners_mmdet3d

CAR_LABEL = 2
RESULT_MODE = 0o644                        # rw-r--r--, as an ordinary open() under the usual umask 022
MAX_FILE_BYTES = 64 * 1024 * 1024          # a frame of a few hundred boxes is a few tens of kB
_ID = re.compile(r"^[0-9]{6}$")


class ResultsError(EmiffCoreError):
    """A result file or folder that is not in the submission format (one line: file, field, expected, got)."""


def _check_id(vehicle_id: str) -> str:
    if not isinstance(vehicle_id, str) or not _ID.match(vehicle_id):
        raise ResultsError(f"vehicle_id must be a 6-digit string such as '015438', got {vehicle_id!r}")
    return vehicle_id


def frame_record(boxes: np.ndarray, scores: np.ndarray, ab_cost: float) -> dict:
    """(N, 7) boxes (geometry/boxes.py layout, vehicle_lidar) and (N,) scores -> the submission dict."""
    boxes = np.asarray(boxes, dtype=np.float64).reshape(-1, 7)
    scores = np.asarray(scores, dtype=np.float64).reshape(-1)
    if len(scores) != len(boxes):
        raise ResultsError(f"write_results: {len(boxes)} boxes but {len(scores)} scores; expected one score per box")
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise ResultsError("write_results: boxes and scores must be finite")
    ab = float(ab_cost)
    if not math.isfinite(ab) or ab < 0:
        raise ResultsError(f"write_results: ab_cost must be a finite number >= 0, got {ab_cost!r}")
    if len(boxes) == 0:   # the official dummy (docs/evaluation.md#range-buckets)
        corners, labels, scores_out = np.zeros((1, 8, 3)), [0], [0.0]
    else:
        corners, labels, scores_out = corners_mmdet3d(boxes), [CAR_LABEL] * len(boxes), scores.tolist()
    return {"boxes_3d": corners.tolist(), "labels_3d": labels, "scores_3d": scores_out,
            "ab_cost": int(ab) if ab.is_integer() else ab}


def write_results(out_dir: Path | str, vehicle_id: str, boxes: np.ndarray, scores: np.ndarray,
                  ab_cost: float) -> Path:
    """Write `{out_dir}/{vehicle_id}.json` atomically; returns its path."""
    out = Path(out_dir)
    out.mkdir(parents=True, exist_ok=True)
    path = out / f"{_check_id(vehicle_id)}.json"
    text = json.dumps(frame_record(boxes, scores, ab_cost))
    fd, tmp = tempfile.mkstemp(prefix=f".{vehicle_id}.", suffix=".tmp", dir=out)
    try:
        os.fchmod(fd, RESULT_MODE)   # mkstemp makes 0600; a result file is for others to read too
        with os.fdopen(fd, "w") as f:
            f.write(text)
        os.replace(tmp, path)
    except BaseException:
        Path(tmp).unlink(missing_ok=True)
        raise
    return path


def _numbers(value, path: Path, name: str, shape_tail: tuple) -> np.ndarray:
    try:
        arr = np.asarray(value, dtype=np.float64)
    except (TypeError, ValueError):
        raise ResultsError(f"{path}: {name} must be a (nested) list of numbers, got {type(value).__name__}") from None
    if arr.size == 0:
        arr = arr.reshape((0,) + shape_tail)
    want = "(N" + "".join(f", {d}" for d in shape_tail) + ")"
    if arr.ndim != 1 + len(shape_tail) or arr.shape[1:] != shape_tail:
        raise ResultsError(f"{path}: {name} must have shape {want}, got {arr.shape}")
    if not np.isfinite(arr).all():
        raise ResultsError(f"{path}: {name} holds non-finite values")
    return arr


def read_result_file(path: Path | str) -> tuple[np.ndarray, np.ndarray, np.ndarray, float]:
    """One file -> (corners (N, 8, 3) mmdet3d order, labels (N,) int64, scores (N,), ab_cost)."""
    path = Path(path)
    size = path.stat().st_size
    if size > MAX_FILE_BYTES:
        raise ResultsError(f"{path}: {size} B is over the {MAX_FILE_BYTES} B limit for one frame")
    try:
        obj = json.loads(path.read_bytes())
    except (json.JSONDecodeError, UnicodeDecodeError) as e:
        raise ResultsError(f"{path}: not valid JSON ({e})") from None
    if not isinstance(obj, dict):
        raise ResultsError(f"{path}: expected a JSON object with boxes_3d/labels_3d/scores_3d/ab_cost, got {type(obj).__name__}")
    for key in ("boxes_3d", "labels_3d", "scores_3d"):
        if key not in obj:
            raise ResultsError(f"{path}: missing field {key!r}")
    corners = _numbers(obj["boxes_3d"], path, "boxes_3d", (8, 3))
    labels_f = _numbers(obj["labels_3d"], path, "labels_3d", ())
    scores = _numbers(obj["scores_3d"], path, "scores_3d", ())
    if not (labels_f == np.round(labels_f)).all():
        raise ResultsError(f"{path}: labels_3d must be integers, got {labels_f[labels_f != np.round(labels_f)][:3].tolist()}")
    if not (len(labels_f) == len(scores) == len(corners)):
        raise ResultsError(f"{path}: {len(corners)} boxes_3d, {len(labels_f)} labels_3d, {len(scores)} scores_3d; "
                           "expected equal counts")
    ab = obj.get("ab_cost", 0)   # absent in some third-party files: 0 bytes sent
    if isinstance(ab, bool) or not isinstance(ab, (int, float)) or not math.isfinite(ab) or ab < 0:
        raise ResultsError(f"{path}: ab_cost must be a number >= 0, got {ab!r}")
    return corners, labels_f.astype(np.int64), scores, float(ab)


def read_results(results_dir: Path | str) -> dict[str, tuple[np.ndarray, np.ndarray, np.ndarray, float]]:
    """Every `{6-digit id}.json` of a folder -> {vehicle_id: (corners (N,8,3), labels, scores, ab_cost)}.

    Other files (temporaries of an ongoing write, notes) are skipped.
    """
    d = Path(results_dir)
    if not d.is_dir():
        raise ResultsError(f"{d}: results folder not found (expected one {{vehicle_id}}.json per frame)")
    out = {}
    for path in sorted(d.glob("*.json")):
        if _ID.match(path.stem):
            out[path.stem] = read_result_file(path)
    return out
