"""Rasteriser for the synthetic scenes (numpy + OpenCV): ground by per-pixel ray casting, objects as
Lambert-shaded cuboid parts in a z-buffer, with near-plane clipping, so perspective and occlusion are
exact for the pinhole model the toolkit projects with (K only, no distortion: docs/architecture.md#the-dair-v2x-c-folder).

`render_view(scene, k, side)` -> (BGR uint8 (H,W,3), instance ids int32 (H,W)); id = car index + 1
(scene.cars order, ego = 1 appears only in the infrastructure view), 0 = ground, sky and clutter
(buildings and poles carry -1 while drawing, so shadows fall on the ground only).
"""
from __future__ import annotations

import cv2
import numpy as np

from emiff_core.geometry.boxes import corners_dair
from emiff_core.geometry.transforms import inv_T, transform_points
from replay.synthetic.ground import ground_colour, sky_colour, texture
from replay.synthetic.scene import Camera, Scene

Z_NEAR_M = 0.1
HAZE_M = 450.0
HAZE_BGR = np.array([200.0, 195.0, 185.0])
GLASS = (45, 38, 32)
TYRE = (28, 28, 30)
# DAIR corner order (boxes.py): faces as corner quads, outward normals in the box frame
FACES = ((0, 1, 5, 4), (2, 3, 7, 6), (3, 0, 4, 7), (1, 2, 6, 5), (4, 5, 6, 7))   # front, back, left, right, top
# parts in units of the box (x0, x1, y0, y1, z0, z1 as fractions of l, w, h from the centre / bottom) and the
# colour of (front, back, sides, top): "B" body, "G" glass, "T" tyre band, "C" cargo
PARTS = {
    "Car": ((-.5, .5, -.5, .5, 0, .2, "TTTT"), (-.5, .5, -.5, .5, .2, .55, "BBBB"), (-.38, .22, -.46, .46, .55, 1, "GGGB")),
    "Van": ((-.5, .5, -.5, .5, 0, .15, "TTTT"), (-.5, .5, -.5, .5, .15, .5, "BBBB"), (-.5, .3, -.48, .48, .5, 1, "GBBB")),
    "Truck": ((-.5, .5, -.5, .5, 0, .12, "TTTT"), (.3, .5, -.5, .5, .12, .55, "BBBB"), (.3, .5, -.48, .48, .55, .8, "GBGB"),
              (-.5, .28, -.5, .5, .12, 1, "CCCC")),
    "Bus": ((-.5, .5, -.5, .5, 0, .1, "TTTT"), (-.5, .5, -.5, .5, .1, .4, "BBBB"), (-.5, .5, -.5, .5, .4, .8, "GGGB"),
            (-.5, .5, -.5, .5, .8, 1, "BBBB")),
}
_CACHE: dict = {}   # infrastructure background (static camera): (seed, index, W, H) -> buffers


def view(scene: Scene, k: int, side: str) -> tuple[Camera, np.ndarray, float]:
    """(camera, T_cam_L, t_s) of view `side` ("vehicle" | "infra") of frame k."""
    if side == "vehicle":
        t = scene.t_s(scene.veh_image_us[k])
        return scene.veh_cam, inv_T(scene.T_L_vcam(t)), t
    if side == "infra":
        return scene.inf_cam, inv_T(scene.T_L_icam()), scene.t_s(scene.inf_image_us[k])
    raise ValueError(f"side {side!r}: expected 'vehicle' or 'infra'")


def part_corners(box: np.ndarray, part: tuple) -> np.ndarray:
    """(8,3) DAIR-order corners of one part of a (7,) box, in the box's frame of reference (L)."""
    x0, x1, y0, y1, z0, z1 = part[:6]
    l, w, h = box[3:6]
    sub = np.array([box[0], box[1], box[2] - h / 2 + (z0 + z1) / 2 * h, (x1 - x0) * l, (y1 - y0) * w, (z1 - z0) * h, box[6]])
    c = corners_dair(sub)[0]
    shift = np.array([np.cos(box[6]), np.sin(box[6])]) * (x0 + x1) / 2 * l   # part centre along the heading
    c[:, :2] += shift
    return c


def _clip_near(P: np.ndarray) -> np.ndarray:
    """Sutherland-Hodgman against z >= Z_NEAR_M: (n,3) camera-frame polygon -> clipped polygon."""
    out = []
    for i in range(len(P)):
        a, b = P[i], P[(i + 1) % len(P)]
        ina, inb = a[2] >= Z_NEAR_M, b[2] >= Z_NEAR_M
        if ina:
            out.append(a)
        if ina != inb:
            out.append(a + (b - a) * (Z_NEAR_M - a[2]) / (b[2] - a[2]))
    return np.array(out).reshape(-1, 3)


def _clip_rect(uv: np.ndarray, lo: float, hi_x: float, hi_y: float) -> np.ndarray:
    """Clip a convex 2D polygon to [lo, hi_x] x [lo, hi_y] (keeps fixed-point coordinates small)."""
    if uv.min() >= lo and uv[:, 0].max() <= hi_x and uv[:, 1].max() <= hi_y:
        return uv
    for axis, bound, keep_ge in ((0, lo, True), (0, hi_x, False), (1, lo, True), (1, hi_y, False)):
        out = []
        for i in range(len(uv)):
            a, b = uv[i], uv[(i + 1) % len(uv)]
            ina = a[axis] >= bound if keep_ge else a[axis] <= bound
            inb = b[axis] >= bound if keep_ge else b[axis] <= bound
            if ina:
                out.append(a)
            if ina != inb:
                out.append(a + (b - a) * (bound - a[axis]) / (b[axis] - a[axis]))
        uv = np.array(out).reshape(-1, 2)
        if len(uv) < 3:
            break
    return uv


def polygon_pixels(P_cam: np.ndarray, K: np.ndarray, W: int, H: int):
    """Pixels covered by a camera-frame polygon: (x0, y0, mask (h,w) bool) of its image bbox, or None."""
    P = _clip_near(P_cam)
    if len(P) < 3:
        return None
    uv = P[:, :2] / P[:, 2:3] * [K[0, 0], K[1, 1]] + [K[0, 2], K[1, 2]]
    uv = _clip_rect(uv, -2.0, W + 1.0, H + 1.0)
    if len(uv) < 3:
        return None
    x0, y0 = max(int(np.floor(uv[:, 0].min())), 0), max(int(np.floor(uv[:, 1].min())), 0)
    x1, y1 = min(int(np.ceil(uv[:, 0].max())), W - 1), min(int(np.ceil(uv[:, 1].max())), H - 1)
    if x1 < x0 or y1 < y0:
        return None
    m = np.zeros((y1 - y0 + 1, x1 - x0 + 1), np.uint8)
    cv2.fillConvexPoly(m, np.round((uv - [x0, y0]) * 16).astype(np.int32), 1, lineType=cv2.LINE_8, shift=4)
    return x0, y0, m.astype(bool)


class Canvas:
    """Colour, depth and id buffers of one view plus the per-pixel ray terms used for face depths."""

    def __init__(self, cam: Camera):
        W, H, K = cam.width, cam.height, cam.K
        self.K, self.W, self.H = K, W, H
        self.rx = (np.arange(W) - K[0, 2]) / K[0, 0]          # (W,) x/z of each pixel column's ray
        self.ry = (np.arange(H) - K[1, 2]) / K[1, 1]          # (H,)
        self.img = np.zeros((H, W, 3), np.float32)
        self.depth = np.full((H, W), np.inf, np.float32)
        self.ids = np.zeros((H, W), np.int32)

    def face(self, P_cam: np.ndarray, n_cam: np.ndarray, colour: np.ndarray, obj_id: int) -> None:
        """z-buffer one planar convex face (n,3) in camera coordinates with its normal (back faces culled
        by the caller)."""
        hit = polygon_pixels(P_cam, self.K, self.W, self.H)
        if hit is None:
            return
        x0, y0, m = hit
        h, w = m.shape
        d = float(n_cam @ P_cam[0])
        # plane n·X = d with X = z·(rx, ry, 1): z = d / (n·(rx, ry, 1))
        denom = n_cam[0] * self.rx[None, x0:x0 + w] + n_cam[1] * self.ry[y0:y0 + h, None] + n_cam[2]
        with np.errstate(divide="ignore", invalid="ignore"):
            z = (d / denom).astype(np.float32)                 # (h, w)
        zb = self.depth[y0:y0 + h, x0:x0 + w]
        upd = m & (z < zb) & (z > 0)
        zb[upd] = z[upd]
        self.img[y0:y0 + h, x0:x0 + w][upd] = colour
        self.ids[y0:y0 + h, x0:x0 + w][upd] = obj_id

    def may_see(self, c_cam: np.ndarray) -> bool:
        """Conservative frustum test of a box's (8,3) camera-frame corners."""
        front = c_cam[:, 2] >= Z_NEAR_M
        if not front.any():
            return False
        if not front.all():
            return True
        u = c_cam[:, 0] / c_cam[:, 2] * self.K[0, 0] + self.K[0, 2]
        v = c_cam[:, 1] / c_cam[:, 2] * self.K[1, 1] + self.K[1, 2]
        return not (u.max() < -1 or u.min() > self.W or v.max() < -1 or v.min() > self.H)


def _shade(albedo, n_L: tuple, sun_L: np.ndarray) -> np.ndarray:
    """Lambert: ambient sky light plus the sun, per face."""
    lam = max(0.0, n_L[0] * sun_L[0] + n_L[1] * sun_L[1] + n_L[2] * sun_L[2])
    return np.clip(np.asarray(albedo, np.float32) * (0.42 + 0.68 * lam + 0.12 * n_L[2]), 0, 255)


def draw_box(cv: Canvas, T_cam_L: np.ndarray, box: np.ndarray, parts, colours: dict, sun_L, obj_id: int) -> None:
    """All camera-facing faces of all parts of one upright object (parts share the box's yaw)."""
    if not cv.may_see(transform_points(T_cam_L, corners_dair(box)[0])):
        return
    cam_L = -T_cam_L[:3, :3].T @ T_cam_L[:3, 3]                # camera centre in L
    c, s = float(np.cos(box[6])), float(np.sin(box[6]))
    normals = ((c, s, 0.0), (-c, -s, 0.0), (-s, c, 0.0), (s, -c, 0.0), (0.0, 0.0, 1.0))   # FACES order
    for part in parts:
        c_L = part_corners(box, part)
        c_cam = transform_points(T_cam_L, c_L)
        for f, quad in enumerate(FACES):
            n, q0 = normals[f], c_L[quad[0]]
            if n[0] * (q0[0] - cam_L[0]) + n[1] * (q0[1] - cam_L[1]) + n[2] * (q0[2] - cam_L[2]) >= 0:
                continue                                      # back face
            key = part[6][(0, 1, 2, 2, 3)[f]]                  # colour letters: front, back, sides, top
            cv.face(c_cam[list(quad)], T_cam_L[:3, :3] @ n, _shade(colours[key], n, sun_L), obj_id)


def _car_colours(car) -> dict:
    cargo = (230, 230, 228) if car.colour[0] > 150 else (200, 200, 196)
    return {"B": car.colour, "G": GLASS, "T": TYRE, "C": cargo}


def _ground_layer(scene: Scene, cam: Camera, T_cam_L: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(H,W,3) colour of ground and sky, (H,W) depth (camera z) of the ground, inf for the sky."""
    cv = Canvas(cam)
    R_L_cam, o = inv_T(T_cam_L)[:3, :3], inv_T(T_cam_L)[:3, 3]
    rays = np.stack(np.broadcast_arrays(cv.rx[None, :], cv.ry[:, None], 1.0), -1) @ R_L_cam.T   # (H,W,3) in L
    with np.errstate(divide="ignore"):
        t = np.where(rays[..., 2] < -1e-4, -o[2] / rays[..., 2], np.inf)                     # ray length, z_cam=t
    ground = t < 2000
    # float32 is plenty for shading (L coordinates are within ~2 km of the crossing) and twice as fast
    hit = (o[:2] + rays[ground][:, :2] * t[ground][:, None]).astype(np.float32)
    img = np.empty((cam.height, cam.width, 3), np.float32)
    img[~ground] = sky_colour(rays[~ground])
    img[ground] = ground_colour(hit[:, 0], hit[:, 1], texture(scene.texture_seed))
    return img, np.where(ground, t, np.inf).astype(np.float32)


def _shadows(scene: Scene, cv: Canvas, T_cam_L, boxes: np.ndarray) -> None:
    """Darken the ground (only) under each car's sun shadow: hull of footprint and footprint + offset."""
    s = scene.sun_L
    mask = np.zeros((cv.H, cv.W), bool)
    for b in boxes:
        foot = corners_dair(b)[0, :4, :2]
        pts = np.concatenate([foot, foot - s[:2] / s[2] * b[5] * 0.8]).astype(np.float32)
        hull = cv2.convexHull(pts)[:, 0].astype(np.float64)
        P = transform_points(T_cam_L, np.c_[hull, np.full(len(hull), 0.01)])
        hit = polygon_pixels(P, cv.K, cv.W, cv.H)
        if hit is not None:
            x0, y0, m = hit
            mask[y0:y0 + m.shape[0], x0:x0 + m.shape[1]] |= m
    mask &= (cv.ids == 0) & np.isfinite(cv.depth)   # ground only: clutter has id -1, cars > 0
    cv.img[mask] *= 0.55


def _background(scene: Scene, cam: Camera, T_cam_L: np.ndarray, side: str) -> Canvas:
    """Ground, sky and static clutter; the infrastructure camera is static, so its layer is cached."""
    key = (scene.seed, scene.index, cam.width, cam.height)
    if side == "infra" and key in _CACHE:
        img, depth, ids = _CACHE[key]
    else:
        cv = Canvas(cam)
        cv.img, cv.depth = _ground_layer(scene, cam, T_cam_L)
        for st in scene.statics:
            if not (side == "infra" and st.kind == "infra_pole"):
                draw_box(cv, T_cam_L, st.box_L, ((-.5, .5, -.5, .5, 0, 1, "BBBB"),), {"B": st.colour}, scene.sun_L, -1)
        img, depth, ids = cv.img, cv.depth, cv.ids
        if side == "infra":
            _CACHE.clear()
            _CACHE[key] = (img, depth, ids)
    cv = Canvas(cam)
    cv.img, cv.depth, cv.ids = img.copy(), depth.copy(), ids.copy()
    return cv


def _finish(scene: Scene, cv: Canvas, k: int, side: str) -> np.ndarray:
    """Haze by depth, soft optics (3x3 blur, pixel ~ 1/2 of the full-size pixel), sensor noise -> uint8."""
    f = np.where(np.isfinite(cv.depth), 1 - np.exp(-cv.depth / HAZE_M), 0.0)[..., None]
    img = cv.img * (1 - f) + HAZE_BGR * f
    img = cv2.GaussianBlur(img, (3, 3), 0.6)
    rng = np.random.default_rng([scene.seed, 3, scene.index, k, side == "infra"])
    img += rng.standard_normal(img.shape, dtype=np.float32) * 2.5
    return np.clip(img + 0.5, 0, 255).astype(np.uint8)


def render_view(scene: Scene, k: int, side: str, only: list[int] | None = None,
                background: bool = True) -> tuple[np.ndarray, np.ndarray]:
    """Render frame k seen by `side` at its own image time: (BGR uint8 (H,W,3), ids int32 (H,W)).

    only: car indices to draw (default all; the ego is never drawn in its own camera).
    background=False skips ground, sky, clutter and shadows (silhouettes for occlusion tests).
    """
    cam, T_cam_L, t = view(scene, k, side)
    boxes = scene.boxes_L(t)
    idx = [i for i in (range(len(scene.cars)) if only is None else only) if not (side == "vehicle" and i == 0)]
    cv = _background(scene, cam, T_cam_L, side) if background else Canvas(cam)
    if background:
        _shadows(scene, cv, T_cam_L, boxes[idx])
    for i in idx:
        car = scene.cars[i]
        draw_box(cv, T_cam_L, boxes[i], PARTS[car.kind], _car_colours(car), scene.sun_L, i + 1)
    return _finish(scene, cv, k, side), np.maximum(cv.ids, 0)
