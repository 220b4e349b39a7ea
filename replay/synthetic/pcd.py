"""Coarse synthetic LiDAR sweeps (ground plane + car boxes, ray cast) and a binary PCD writer.

The toolkit reads PCD fields x, y, z, intensity (docs/architecture.md#the-dair-v2x-c-folder); these files exist so that every
`pointcloud_path` in the data_info files points at a valid cloud, not to train LiDAR models on.
"""
from __future__ import annotations

from pathlib import Path

import numpy as np

from replay.synthetic.traffic import Car

VEHICLE_BEAMS_DEG = np.linspace(-16.0, 4.0, 24)     # a coarse spinning LiDAR on the roof
INFRA_BEAMS_DEG = np.linspace(-28.0, -1.0, 32)      # looks down from the pole
N_AZIMUTH = 180
MAX_RANGE_M = 150.0


def cast(T_L_sensor: np.ndarray, boxes_L: np.ndarray, beams_deg: np.ndarray, rng: np.random.Generator) -> np.ndarray:
    """(N,4) float32 points (x, y, z, intensity 0-255) in the sensor frame: first hit of each ray on the
    ground (z = 0 in L) or on a car box (M,7); rays that hit nothing within MAX_RANGE_M are dropped."""
    az = np.linspace(0, 2 * np.pi, N_AZIMUTH, endpoint=False)
    el = np.deg2rad(beams_deg)
    d_s = np.stack([np.cos(el)[:, None] * np.cos(az), np.cos(el)[:, None] * np.sin(az),
                    np.repeat(np.sin(el)[:, None], len(az), 1)], -1).reshape(-1, 3)   # (R,3) sensor frame
    d_L, o = d_s @ T_L_sensor[:3, :3].T, T_L_sensor[:3, 3]
    with np.errstate(divide="ignore"):
        t = np.where(d_L[:, 2] < -1e-6, -o[2] / d_L[:, 2], np.inf)                    # (R,) ground
    hit_car = np.zeros(len(t), bool)
    for b in boxes_L:                                  # slab test in each box's own frame
        c, s = np.cos(b[6]), np.sin(b[6])
        R_bL = np.array([[c, s, 0.0], [-s, c, 0.0], [0.0, 0.0, 1.0]])
        ob, db = R_bL @ (o - b[:3]), d_L @ R_bL.T
        with np.errstate(divide="ignore", invalid="ignore"):
            t1, t2 = (-b[3:6] / 2 - ob) / db, (b[3:6] / 2 - ob) / db                 # (R,3)
        t_in, t_out = np.nanmax(np.minimum(t1, t2), 1), np.nanmin(np.maximum(t1, t2), 1)
        hit = (t_in <= t_out) & (t_in > 0) & (t_in < t)
        t = np.where(hit, t_in, t)
        hit_car |= hit                                  # a later box can only be nearer, still a car
    keep = t < MAX_RANGE_M
    r = t[keep] + rng.normal(0, 0.02, keep.sum())
    pts = d_s[keep] * r[:, None]
    inten = np.where(hit_car[keep], rng.uniform(30, 90, keep.sum()), rng.uniform(5, 20, keep.sum()))
    return np.c_[pts, inten].astype(np.float32)


def write_pcd(path: Path, pts: np.ndarray) -> None:
    """Binary PCD v0.7 with float32 fields x y z intensity."""
    pts = np.ascontiguousarray(pts, dtype="<f4").reshape(-1, 4)
    header = ("# .PCD v0.7 - Point Cloud Data file format\nVERSION 0.7\nFIELDS x y z intensity\nSIZE 4 4 4 4\n"
              f"TYPE F F F F\nCOUNT 1 1 1 1\nWIDTH {len(pts)}\nHEIGHT 1\nVIEWPOINT 0 0 0 1 0 0 0\n"
              f"POINTS {len(pts)}\nDATA binary\n")
    path.write_bytes(header.encode("ascii") + pts.tobytes())


def read_pcd_binary(path: Path) -> np.ndarray:
    """(N,4) points of a file written by write_pcd (tests; no general PCD reader)."""
    raw = path.read_bytes()
    end = raw.index(b"DATA binary\n") + len(b"DATA binary\n")
    n = int([ln for ln in raw[:end].decode("ascii").splitlines() if ln.startswith("POINTS")][0].split()[1])
    if len(raw) - end != n * 16:
        raise ValueError(f"{path}: POINTS {n} needs {n * 16} B of data, file has {len(raw) - end} B")
    return np.frombuffer(raw[end:], "<f4").reshape(n, 4)


def sweep_boxes(cars: tuple[Car, ...], t_s: float, skip_ego: bool) -> np.ndarray:
    """(M,7) boxes of the cars the sweep can hit at time t."""
    return np.stack([c.box_L(t_s) for c in cars if not (skip_ego and c.ego)])
