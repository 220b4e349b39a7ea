"""Score per-frame predictions against a split's GT with the DAIR-V2X protocol (numpy only, no torch).

Used by `emiff eval` (result files, a recording, a checkpoint) and by validation in `emiff train`.
"""
from __future__ import annotations

import numpy as np

from emiff_core.evaluate import Evaluator


def score(pairs, results: dict, protocol: str = "dair") -> tuple[dict, Evaluator, int, int]:
    """PairSamples (dataset order) + {vehicle_id: (corners, labels, scores, ab)} -> (result dict, evaluator,
    split frames without a result, results outside the split). GT: world_8_points through the true inverse
    of T_world_vehicle_lidar."""
    ev = Evaluator(protocol)
    missing = 0
    empty = (np.zeros((0, 8, 3)), np.zeros(0, np.int64), np.zeros(0), 0.0)
    for pair in pairs:
        T_vehicle_world = np.linalg.inv(np.asarray(pair.T_world_vehicle_lidar, dtype=np.float64))
        world = np.asarray(pair.gt_corners_world, dtype=np.float64).reshape(-1, 8, 3)
        gt = world @ T_vehicle_world[:3, :3].T + T_vehicle_world[:3, 3]       # (G, 8, 3) vehicle_lidar
        if pair.vehicle_id not in results:
            missing += 1
        corners, labels, scores, ab = results.get(pair.vehicle_id, empty)
        ev.add_frame(gt, corners, labels, scores, ab, frame_id=pair.vehicle_id)
    extra = len(set(results) - {p.vehicle_id for p in pairs})
    return ev.result(), ev, missing, extra
