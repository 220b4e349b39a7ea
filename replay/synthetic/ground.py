"""Procedural ground of the intersection frame L: asphalt with noise and patches, lane markings, stop
lines, crosswalks, kerbs, paved sidewalks and lots beyond; plus the sky. Widths from traffic.py.

Everything is a vectorised function of the ground hit point (x, y) in L (metres), so one call colours
every ground pixel of a view.
"""
from __future__ import annotations

from functools import lru_cache

import cv2
import numpy as np

from replay.synthetic.traffic import LANE_W_M, ROAD_A_HALF_M as HA, ROAD_B_HALF_M as HB, SIDEWALK_M, STOP_LINE_GAP_M

LINE_HALF_M = 0.075          # lane line 15 cm wide
DASH_M, DASH_PERIOD_M = 3.0, 9.0
FINE_M, COARSE_M = 0.04, 1.5  # texel sizes of the two noise tiles
# BGR tint per material (asphalt, white, yellow, kerb, paving, grass/dirt), times a brightness level
TINTS = np.array([[1.02, 1.0, 0.97], [1.0, 1.015, 1.025], [0.19, 0.85, 1.05], [1.0, 1.0, 1.0],
                  [0.97, 1.0, 1.03], [0.8, 1.15, 1.0]], np.float32)


@lru_cache(maxsize=4)
def texture(seed: int) -> tuple[np.ndarray, np.ndarray]:
    """(256,256) fine grain and (64,64) large patches, both ~N(0,1), tiled over the ground."""
    rng = np.random.default_rng([seed, 7])
    fine, coarse = _wrap_blur(rng.normal(0, 1, (256, 256)), 0.8), _wrap_blur(rng.normal(0, 1, (64, 64)), 2.0)
    return fine / fine.std(), coarse / coarse.std()


def _wrap_blur(a: np.ndarray, sigma: float) -> np.ndarray:
    """Gaussian blur with periodic borders (tile 3x3, blur, keep the middle), so the tile repeats seamlessly."""
    n = a.shape[0]
    return cv2.GaussianBlur(np.tile(a.astype(np.float32), (3, 3)), (0, 0), sigma)[n:2 * n, n:2 * n]


def _lookup(tile: np.ndarray, x: np.ndarray, y: np.ndarray, texel_m: float) -> np.ndarray:
    n = tile.shape[0]
    return tile[np.floor(x / texel_m).astype(np.int32) & (n - 1), np.floor(y / texel_m).astype(np.int32) & (n - 1)]  # n = 2^j


def _road_lines(along: np.ndarray, across: np.ndarray, outer_m: float) -> tuple[np.ndarray, np.ndarray]:
    """(white, yellow) masks of one road's lines in its own coordinates (along the road, across it)."""
    a = np.abs(across)
    yellow = np.abs(a - 0.2) < LINE_HALF_M                                         # double centre line
    dashes = (np.abs(a - LANE_W_M) < LINE_HALF_M) & (np.mod(along, DASH_PERIOD_M) < DASH_M)
    edge = np.abs(a - 2 * LANE_W_M) < LINE_HALF_M if outer_m > 2 * LANE_W_M + 0.5 else np.zeros_like(a, bool)
    return dashes | edge, yellow


def ground_colour(x: np.ndarray, y: np.ndarray, tex: tuple[np.ndarray, np.ndarray]) -> np.ndarray:
    """(N,) ground points in L -> (N,3) BGR float: a material index and a brightness per point."""
    fine, coarse = _lookup(tex[0], x, y, FINE_M), _lookup(tex[1], x, y, COARSE_M)
    ax, ay = np.abs(x), np.abs(y)
    on_a, on_b = ay <= HA, ax <= HB
    road = on_a | on_b
    seg_a = on_a & (ax > HB + SIDEWALK_M)          # road A outside the crossing and its crosswalks
    seg_b = on_b & (ay > HA + SIDEWALK_M)
    wa, ya = _road_lines(x, y, HA)
    wb, yb = _road_lines(y, x, HB)
    stop_a = (ax > HB + STOP_LINE_GAP_M) & (ax < HB + STOP_LINE_GAP_M + 0.4) & (x * y > 0) & (ay < 2 * LANE_W_M)
    stop_b = (ay > HA + STOP_LINE_GAP_M) & (ay < HA + STOP_LINE_GAP_M + 0.4) & (x * y < 0) & (ax < 2 * LANE_W_M)
    cross_a = on_a & (ax > HB + 1) & (ax < HB + SIDEWALK_M) & (np.mod(y, 1.2) < 0.6) & (ay < HA - 0.3)
    cross_b = on_b & (ay > HA + 1) & (ay < HA + SIDEWALK_M) & (np.mod(x, 1.2) < 0.6) & (ax < HB - 0.3)
    white = (seg_a & wa) | (seg_b & wb) | stop_a | stop_b | cross_a | cross_b
    yellow = (seg_a & ya) | (seg_b & yb)
    kerb = ~road & ((ay <= HA + 0.3) | (ax <= HB + 0.3))
    walk = ~road & ~kerb & ((ay <= HA + SIDEWALK_M) | (ax <= HB + SIDEWALK_M))
    joints = (np.mod(x, 1.0) < 0.05) | (np.mod(y, 1.0) < 0.05)
    wear = np.clip(0.85 + 0.12 * coarse + 0.05 * fine, 0.55, 1.05)                # worn paint
    # materials: 0 asphalt, 1 white paint, 2 yellow paint, 3 kerb, 4 paving, 5 grass / dirt
    mat = np.select([yellow, white, road, kerb, walk], [2, 1, 0, 3, 4], 5)
    level = np.select([mat == 0, mat <= 2, mat == 3, mat == 4],
                      [88 + 9 * fine + 7 * coarse, 205 * wear, 175 + 5 * fine, 150 + 6 * fine + 5 * coarse - 30 * joints],
                      80 + 10 * coarse + 6 * fine)
    return (level[:, None] * TINTS[mat]).astype(np.float32)


def sky_colour(rays: np.ndarray) -> np.ndarray:
    """(..., 3) rays (any length) -> (..., 3) BGR: pale at the horizon, bluer towards the zenith."""
    elev = np.clip(rays[..., 2] / np.linalg.norm(rays, axis=-1), 0, 1)[..., None]
    horizon, zenith = np.array([215.0, 205.0, 190.0]), np.array([200.0, 150.0, 105.0])
    return horizon + (zenith - horizon) * np.sqrt(elev)
