"""Strict, one-line-error parsing of the untrusted values inside DAIR-V2X-C files.

Numbers may be JSON numbers or strings (some releases store strings, docs/architecture.md#the-dair-v2x-c-folder): every number
goes through float(), never eval. Each helper takes the file path and the field name so that a failure
becomes a DatasetError naming both (errors.py).
"""
from __future__ import annotations

import json
import os
import stat
import math
from pathlib import Path

import numpy as np

from emiff_core.data.errors import DatasetError
from emiff_core.geometry.transforms import make_T

# |det| below this is a singular (unusable) calibration matrix; released ones have det 0.81 .. 1.
_MIN_DET = 1e-6


def describe(value: object) -> str:
    """A short description of a JSON value for error messages: its shape, type or (truncated) text."""
    if isinstance(value, str):
        text = value if len(value) <= 40 else value[:37] + "..."
        return f"the string {text!r}"
    if isinstance(value, bool) or value is None:
        return json.dumps(value)
    if isinstance(value, (int, float)):
        return f"the number {value!r}"
    if isinstance(value, dict):
        return f"an object with keys {sorted(value)[:6]}"
    if isinstance(value, list):
        shape = nested_shape(value)
        return "x".join(map(str, shape)) if shape else f"a ragged list of {len(value)}"
    return type(value).__name__


def nested_shape(value: list) -> tuple[int, ...] | None:
    """Shape of a rectangular nested list ((2, 3) for [[1,2,3],[4,5,6]]), None if ragged."""
    if not isinstance(value, list):
        return ()
    if not value:
        return (0,)
    inner = [nested_shape(v) for v in value]
    if any(s is None or s != inner[0] for s in inner):
        return None
    return (len(value),) + inner[0]


MAX_JSON_BYTES = 512 * 2**20   # the largest DAIR-V2X-C data_info is ~10 MB
MAX_INT_DIGITS = 20            # JSON integers: stamps in microseconds have 16 digits
MAX_MAGNITUDE = 1e16           # any number; tighter ranges for stamps and poses below
MAX_POSITION_M = 1e7           # translations of a pose (DAIR world coordinates are thousands of metres)
MAX_STAMP_US = 4_102_444_800_000_000   # 2100-01-01: integer nanoseconds stay far inside int64


def check_regular(path: Path, what: str, origin: str = "", kind: str = "file") -> None:
    """A regular file (not a FIFO, device or folder), or a DatasetError; a missing one names who referred to it."""
    try:
        st = os.stat(path)
    except FileNotFoundError:
        raise DatasetError(path, what, f"an existing {kind}" + (f" (named by {origin})" if origin else ""),
                           "no such file") from None
    except OSError as exc:
        raise DatasetError(path, what, f"a readable {kind}", exc.strerror or type(exc).__name__) from None
    if not stat.S_ISREG(st.st_mode):
        raise DatasetError(path, what, f"a regular {kind}", "a folder" if stat.S_ISDIR(st.st_mode) else
                           "a FIFO, socket or device")


def _json_int(digits: str) -> int:
    if len(digits.lstrip("-")) > MAX_INT_DIGITS:
        raise _JsonLimit(f"an integer of {len(digits.lstrip('-'))} digits (at most {MAX_INT_DIGITS})")
    return int(digits)


def _json_constant(name: str):
    raise _JsonLimit(f"{name} (not JSON)")


class _JsonLimit(ValueError):
    pass


def read_json(path: Path, origin: str = "") -> object:
    """Parse one file; `origin` says who referred to it (shown when it is missing). Regular files only, at most
    MAX_JSON_BYTES, integers of at most MAX_INT_DIGITS digits, no NaN/Infinity, nesting as deep as Python's
    parser allows (a deeper file is one line, not a RecursionError)."""
    check_regular(path, "(file)", origin)
    try:
        with open(path, "rb") as f:
            data = f.read(MAX_JSON_BYTES + 1)
    except OSError as exc:
        raise DatasetError(path, "(file)", "a readable file", exc.strerror or type(exc).__name__) from None
    if len(data) > MAX_JSON_BYTES:
        raise DatasetError(path, "(file)", f"a JSON file of at most {MAX_JSON_BYTES} B", "a larger file")
    try:
        return json.loads(data, parse_int=_json_int, parse_constant=_json_constant)
    except json.JSONDecodeError as exc:
        raise DatasetError(path, "(json)", "valid JSON", f"{exc.msg} at line {exc.lineno} column {exc.colno}") from None
    except UnicodeDecodeError:
        raise DatasetError(path, "(json)", "UTF-8 JSON text", "undecodable bytes") from None
    except _JsonLimit as exc:
        raise DatasetError(path, "(json)", "numbers within the reader's limits", str(exc)) from None
    except RecursionError:
        raise DatasetError(path, "(json)", "JSON nested a few levels deep", "nesting too deep to parse") from None


def read_json_list(path: Path, origin: str = "") -> list:
    obj = read_json(path, origin)
    if not isinstance(obj, list):
        raise DatasetError(path, "(top level)", "a JSON list", describe(obj))
    return obj


def read_json_dict(path: Path, origin: str = "") -> dict:
    obj = read_json(path, origin)
    if not isinstance(obj, dict):
        raise DatasetError(path, "(top level)", "a JSON object", describe(obj))
    return obj


def field(obj: dict, key: str, path: Path, prefix: str = "") -> object:
    """obj[key], or a DatasetError naming `prefix + key`."""
    if not isinstance(obj, dict):
        raise DatasetError(path, prefix.rstrip(".") or "(top level)", "a JSON object", describe(obj))
    if key not in obj:
        raise DatasetError(path, prefix + key, "the key to be present", "no such key")
    return obj[key]


def text(value: object, path: Path, name: str) -> str:
    if not isinstance(value, str):
        raise DatasetError(path, name, "a string", describe(value))
    return value


def number(value: object, path: Path, name: str) -> float:
    """A finite float from a JSON number or a numeric string."""
    if isinstance(value, bool) or not isinstance(value, (int, float, str)):
        raise DatasetError(path, name, "a number", describe(value))
    try:
        out = float(value)
    except (ValueError, OverflowError):
        raise DatasetError(path, name, "a number", describe(value)[:80]) from None
    if not math.isfinite(out) or abs(out) > MAX_MAGNITUDE:
        raise DatasetError(path, name, f"a finite number of magnitude at most {MAX_MAGNITUDE:g}", describe(value)[:80])
    return out


def number_or_zero(value: object, path: Path, name: str) -> float:
    """As number(), but "" means 0 (empty system-error deltas, docs/architecture.md#the-dair-v2x-c-folder and docs/dataset.md#vic-async-k-which-batch-range)."""
    if isinstance(value, str) and not value.strip():
        return 0.0
    return number(value, path, name)


def _fast_array(value: object, shape: tuple[int, ...]) -> np.ndarray | None:
    """np.array of a well-formed nested list of finite numbers or numeric strings, else None (-> slow path).

    numpy parses numeric strings like float() does; bools would pass silently, so they are looked for.
    """
    try:
        a = np.array(value, dtype=np.float64)
    except (TypeError, ValueError):
        return None
    if a.shape != shape or not np.isfinite(a).all():
        return None
    # JSON true/false would become 1/0: scan for them only when such values occur (rare in real files)
    if ((a == 0) | (a == 1)).any() and _has_bool(value):
        return None
    return a


def _has_bool(value: object) -> bool:
    return type(value) is bool or (isinstance(value, list) and any(_has_bool(v) for v in value))


def matrix(value: object, rows: int, cols: int, path: Path, name: str) -> np.ndarray:
    """(rows, cols) float64 from a nested list of numbers."""
    fast = _fast_array(value, (rows, cols)) if isinstance(value, list) else None
    if fast is not None:
        return fast
    shape = nested_shape(value) if isinstance(value, list) else None
    if shape != (rows, cols):
        raise DatasetError(path, name, f"a {rows}x{cols} list of numbers", describe(value))
    return np.array([[number(v, path, f"{name}[{r}][{c}]") for c, v in enumerate(row)]
                     for r, row in enumerate(value)], dtype=np.float64)


def matrices(values: list, rows: int, cols: int, path: Path, names: list[str]) -> np.ndarray:
    """(N, rows, cols) from N nested lists (one array conversion; per-item checks only on failure)."""
    if not values:
        return np.zeros((0, rows, cols))
    fast = _fast_array(values, (len(values), rows, cols))
    if fast is not None:
        return fast
    return np.stack([matrix(v, rows, cols, path, name) for v, name in zip(values, names)])


def flat(value: object, n: int, path: Path, name: str) -> np.ndarray:
    """(n,) float64 from a flat list of n numbers."""
    fast = _fast_array(value, (n,)) if isinstance(value, list) else None
    if fast is not None:
        return fast
    if not isinstance(value, list) or nested_shape(value) != (n,):
        raise DatasetError(path, name, f"a list of {n} numbers", describe(value))
    return np.array([number(v, path, f"{name}[{i}]") for i, v in enumerate(value)], dtype=np.float64)


def vector3(value: object, path: Path, name: str) -> np.ndarray:
    """(3,) translation from [[x],[y],[z]] (the released form) or [x, y, z] (docs/architecture.md#the-dair-v2x-c-folder)."""
    if isinstance(value, list):
        fast = _fast_array(value, (3, 1) if value and isinstance(value[0], list) else (3,))
        if fast is not None:
            return fast.reshape(3)
    shape = nested_shape(value) if isinstance(value, list) else None
    if shape == (3, 1):
        return matrix(value, 3, 1, path, name)[:, 0]
    if shape == (3,):
        return flat(value, 3, path, name)
    raise DatasetError(path, name, "a 3x1 or 3 list of numbers", describe(value))


def linear_map(value: object, path: Path, name: str) -> np.ndarray:
    """(3,3) "rotation" of a calibration file exactly as released (float64, not orthonormalised).

    Released matrices need not be rotations (the infrastructure virtuallidar_to_camera has det ~0.81,
    docs/dataset.md), so only what makes a map unusable is refused: a singular matrix or a reflection
    (det <= 0). Non-finite values are refused by matrix().
    """
    A = matrix(value, 3, 3, path, name)
    det = float(np.linalg.det(A))
    if not det > _MIN_DET:
        what = "singular" if abs(det) <= _MIN_DET else "a reflection"
        raise DatasetError(path, name, "an invertible 3x3 map with det > 0 (used as released)",
                           f"det {det:.3g} ({what})")
    return A


def affine(obj: object, path: Path, prefix: str = "") -> np.ndarray:
    """(4,4) map p' = A p + t from {"rotation": 3x3, "translation": 3x1}, A exactly as released."""
    A = linear_map(field(obj, "rotation", path, prefix), path, prefix + "rotation")
    t = vector3(field(obj, "translation", path, prefix), path, prefix + "translation")
    if np.abs(t).max() > MAX_POSITION_M:
        raise DatasetError(path, prefix + "translation", f"metres within {MAX_POSITION_M:g} of the origin",
                           describe(t.tolist()))
    return make_T(A, t)


def stamp_us(value: object, path: Path, name: str) -> int:
    """Integer microseconds from a string or number ("1626247179676000")."""
    out = None
    if isinstance(value, str) and len(value.strip()) <= MAX_INT_DIGITS:
        try:
            out = int(value.strip())
        except ValueError:
            pass  # "1626247179676000.0" and the like go through float() below
    if out is None:
        f = number(value, path, name)
        if f != int(f):
            raise DatasetError(path, name, "an integer timestamp in microseconds", describe(value))
        out = int(f)
    if not 0 <= out <= MAX_STAMP_US:
        raise DatasetError(path, name, f"a timestamp in microseconds in [0, {MAX_STAMP_US}] (before 2100)",
                           describe(value)[:80])
    return out


def frame_id(rel_path: object, path: Path, name: str) -> str:
    """The 6-digit frame id of an image/pcd path: `path[-10:-4]`, as the toolkit takes it (docs/architecture.md#the-dair-v2x-c-folder)."""
    rel = text(rel_path, path, name)
    fid = rel[-10:-4]
    if len(rel) < 10 or not fid.isdigit() or len(fid) != 6:
        raise DatasetError(path, name, "a path ending in a 6-digit id and a 4-character extension", describe(rel))
    return fid
