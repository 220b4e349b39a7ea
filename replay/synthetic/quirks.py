"""`emiff sample --release-quirks`: write the files the way the released DAIR-V2X-C files are, every
format fact measured on them (docs/dataset.md) instead of the clean form of the default set.

  - the infrastructure camera is NON-RIGID as released: virtuallidar_to_camera holds A = M·R (det 0.81,
    |A·Aᵀ - I| 0.25) and cam_K holds K·M⁻¹, so cam_K·A = K·R still projects every label onto the drawn car;
  - the infrastructure intrinsic file is a whole ROS CameraInfo dump (P is not cam_K);
  - lidar_to_novatel carries `header`, `frame` "ENU" and `child_frame_id` beside `transform`;
  - infra data_info holds both a wide flat batch_start_id/batch_end_id (ids that do not exist) and the
    true valid_batch_splits, plus camera_ip/camera_id/lidar_id; vehicle entries carry those flat infra ids
    (not vehicle ids), with their keys in another order;
  - system_error_offset is always a dict, int 0 deltas where there is no offset;
  - label_world types are lower case; objects the vehicle camera does not see are infra-derived (string
    states/alpha, no `rotation`); no object has a system_error_offset;
  - infra label/camera holds string states/alpha ("3" where unknown) and string 3d_location; in vehicle
    label/camera about one object in nine is 2D-only (int 0 dimensions);
  - one vehicle frame per scene is in a second cooperative pair, with the next infrastructure frame.
"""
from __future__ import annotations

import numpy as np

# the released kind of non-rigid camera: a second calibration folded into the "rotation"
M = np.array([[0.9, 0.0, 0.25], [0.0, 0.9, 0.1], [0.0, 0.0, 1.0]])
FLAT_MARGIN = 9          # the flat infra batch range starts this many ids early and ends this many late


def infra_camera(rt: dict, K: np.ndarray) -> tuple[dict, np.ndarray]:
    """(virtuallidar_to_camera dict with A = M·R, t' = M·t; cam_K·M⁻¹): the same projection as K·[R|t]."""
    R = np.array(rt["rotation"], dtype=np.float64)
    t = np.array(rt["translation"], dtype=np.float64).reshape(3)
    A, t2 = M @ R, M @ t
    K2 = np.asarray(K, dtype=np.float64) @ np.linalg.inv(M)
    return ({"rotation": [[round(float(v), 10) for v in row] for row in A],
             "translation": [[round(float(v), 6)] for v in t2]}, K2)


def camera_info_dump(K: np.ndarray, D: np.ndarray, width: int, height: int, serial: str) -> dict:
    """The released infrastructure intrinsic file: a ROS CameraInfo as JSON, P not equal to cam_K."""
    P = np.hstack([np.asarray(K) * [[0.98], [0.98], [1.0]], np.zeros((3, 1))])
    return {"header": {"seq": 0, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": ""}, "height": int(height),
            "width": int(width), "distortion_model": "plumb_bob", "cam_D": [round(float(v), 6) for v in D],
            "cam_K": [round(float(v), 6) for v in np.asarray(K).ravel()], "R": [1, 0, 0, 0, 1, 0, 0, 0, 1],
            "P": [round(float(v), 6) for v in P.ravel()], "binning_x": 0, "binning_y": 0,
            "roi": {"x_offset": 0, "y_offset": 0, "height": 0, "width": 0, "do_rectify": False},
            "serial_number": serial}


def lidar_to_novatel(rt: dict) -> dict:
    return {"header": {"seq": 0, "stamp": {"secs": 0, "nsecs": 0}, "frame_id": "novatel"}, "transform": rt,
            "frame": "ENU", "child_frame_id": "velodyne"}


def batch_keys(iids: list[str]) -> tuple[dict, dict]:
    """(infra data_info batch keys, vehicle data_info batch keys) of one scene."""
    start, end = int(iids[0]), int(iids[-1])
    flat = {"batch_start_id": f"{max(0, start - FLAT_MARGIN):06d}", "batch_end_id": f"{end + FLAT_MARGIN:06d}"}
    return {**flat, "valid_batch_splits": [{"batch_start_id": iids[0], "batch_end_id": iids[-1]}]}, dict(flat)


def infra_device_keys(intersection: int) -> dict:
    """The infrastructure device fields of a released infra data_info entry (no `ip`)."""
    return {"camera_ip": f"172_18_8_{100 + intersection}", "camera_id": str(intersection), "lidar_id": str(intersection)}


def offset(delta) -> dict:
    """system_error_offset: always a dict; int 0 deltas where the pair has no offset."""
    return {"delta_x": 0, "delta_y": 0} if delta is None else {"delta_x": delta[0], "delta_y": delta[1]}


def label_world_item(lab: dict, seen_by_vehicle: bool) -> dict:
    """A label_world object as released: lower-case type, no per-object offset; infra-derived objects
    (not seen by the vehicle camera) with string states/alpha and no `rotation`."""
    out = {k: v for k, v in lab.items() if k != "system_error_offset"}
    out["type"] = lab["type"].lower()
    if not seen_by_vehicle:
        out.pop("rotation", None)
        out.update(truncated_state=str(lab["truncated_state"]), occluded_state="3", alpha=str(lab["alpha"]))
    return out


def infra_single_label(lab: dict, visible: bool) -> dict:
    """An infra label/camera or label/virtuallidar object: strings for states, alpha and 3d_location."""
    out = dict(lab)
    out.update(truncated_state=str(lab["truncated_state"]),
               occluded_state=str(lab["occluded_state"]) if visible else "3", alpha=str(lab["alpha"]),
               **{"3d_location": {k: str(v) for k, v in lab["3d_location"].items()}})
    return out


def two_d_only(lab: dict) -> dict:
    """A 2D-only vehicle label/camera object: the 2D fields kept, 3D ones int 0."""
    return {**lab, "3d_dimensions": {"h": 0, "w": 0, "l": 0}, "3d_location": {"x": 0, "y": 0, "z": 0},
            "rotation": 0}


def repeat_a_vehicle_frame(entries: list[tuple[dict, dict, dict]]) -> list[dict]:
    """Cooperative entries of one scene, with frame 1's vehicle frame in a second pair (the next infra
    frame, its own offset), right after its first pair, as the full release does."""
    coop = [e[2] for e in entries]
    if len(coop) < 3:
        return coop
    extra = dict(coop[1])
    for key in ("infrastructure_image_path", "infrastructure_pointcloud_path", "system_error_offset"):
        extra[key] = coop[2][key]
    return coop[:2] + [extra] + coop[2:]
