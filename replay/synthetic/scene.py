"""One synthetic scene ("batch"): an intersection, its traffic, the vehicle and infrastructure rigs, timing.

Frames (naming as in emiff_core/geometry/transforms.py, T_a_b maps b -> a):
  L             the intersection frame (replay/synthetic/traffic.py); T_world_L puts it in the DAIR world
                frame, translations in the thousands of metres (docs/architecture.md#the-dair-v2x-c-folder novatel_to_world example).
  lidar         vehicle LiDAR: x forward, y left, z up, ~1.8 m above the ground (GT bottoms near z = -1.8).
  novatel       offset and slightly rotated from the LiDAR, so lidar_to_novatel ∘ novatel_to_world is exercised.
  vcam, icam    camera optical frames (x right, y down, z forward).
  vlidar        infrastructure virtual LiDAR: origin on the pole, x-y parallel to the ground, z up (docs/architecture.md#the-dair-v2x-c-folder).
All motion is linear in time, so the pose of everything at every timestamp is exact; the writer, the
renderer and the tests all read it from here. The rigs are fixed per vehicle / per intersection, as in
the real data; the vehicle's pose in L is taken at each vehicle *image* time (the calibration the toolkit
projects labels with), the point clouds at their own times.
"""
from __future__ import annotations

from dataclasses import dataclass

import numpy as np

from emiff_core.geometry.transforms import inv_T, make_T, transform_points
from replay.synthetic.traffic import ROAD_A_HALF_M, ROAD_B_HALF_M, SIDEWALK_M, Car, make_traffic

FULL_SIZE = (1920, 1080)
FRAME_US = 100_000                       # 10 Hz vehicle frames
N_INTERSECTIONS = 8                      # scenes share intersections, as DAIR-V2X-C batches do
BASE_STAMP_US = 1_626_247_000_000_000    # July 2021, like the released timestamps (docs/architecture.md#the-dair-v2x-c-folder)
# optical axes in a body frame with x forward, y left, z up: z_opt = x, x_opt = -y, y_opt = -z
R_BODY_OPTICAL = np.array([[0.0, 0.0, 1.0], [-1.0, 0.0, 0.0], [0.0, -1.0, 0.0]])


def Rz(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, -s, 0.0], [s, c, 0.0], [0.0, 0.0, 1.0]])


def Ry(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[c, 0.0, s], [0.0, 1.0, 0.0], [-s, 0.0, c]])


def Rx(a: float) -> np.ndarray:
    c, s = np.cos(a), np.sin(a)
    return np.array([[1.0, 0.0, 0.0], [0.0, c, -s], [0.0, s, c]])


def euler(yaw: float, pitch: float, roll: float) -> np.ndarray:
    """Rz(yaw) Ry(pitch) Rx(roll); positive pitch tips the x axis down."""
    return Rz(yaw) @ Ry(pitch) @ Rx(roll)


@dataclass(frozen=True)
class Camera:
    K: np.ndarray        # (3,3) at the image size written
    D: np.ndarray        # (5,) plumb_bob, written but never applied (the toolkit never undistorts, docs/architecture.md#the-dair-v2x-c-folder)
    width: int
    height: int


@dataclass(frozen=True)
class Static:
    box_L: np.ndarray    # (7,) box in L (boxes.py layout)
    colour: tuple[int, int, int]
    kind: str            # "building" | "pole" | "infra_pole"


@dataclass(frozen=True)
class Scene:
    index: int                       # batch id
    seed: int
    intersection: int
    T_world_L: np.ndarray            # (4,4)
    cars: tuple[Car, ...]            # cars[0] is the ego vehicle
    statics: tuple[Static, ...]
    sun_L: np.ndarray                # (3,) unit vector towards the sun
    veh_cam: Camera
    inf_cam: Camera
    T_lidar_vcam: np.ndarray         # (4,4) vehicle camera pose in the LiDAR frame
    T_novatel_lidar: np.ndarray      # (4,4) = lidar_to_novatel
    lidar_height_m: float
    lidar_tilt: tuple[float, float]  # (pitch, roll) rad of the LiDAR mount
    ego_yaw_rad: float
    T_L_vlidar: np.ndarray           # (4,4) infra virtual LiDAR pose in L
    T_vlidar_icam: np.ndarray        # (4,4) infra camera pose in the virtual LiDAR frame
    base_us: int
    veh_image_us: np.ndarray         # (F,) int64 stamps
    veh_pcd_us: np.ndarray
    inf_image_us: np.ndarray
    inf_pcd_us: np.ndarray
    deltas: tuple[tuple[float, float] | None, ...]  # per pair system error offset; None = written ""
    texture_seed: int

    @property
    def n_frames(self) -> int:
        return len(self.veh_image_us)

    def t_s(self, stamp_us: int) -> float:
        return (int(stamp_us) - self.base_us) / 1e6

    def boxes_L(self, t_s: float) -> np.ndarray:
        """(M,7) all cars (ego first) at time t, in L."""
        return np.stack([c.box_L(t_s) for c in self.cars])

    def T_L_lidar(self, t_s: float) -> np.ndarray:
        ego = self.cars[0]
        x, y = ego.along(t_s), ego.lateral_m
        return make_T(euler(self.ego_yaw_rad, *self.lidar_tilt), [x, y, self.lidar_height_m])

    def T_L_vcam(self, t_s: float) -> np.ndarray:
        return self.T_L_lidar(t_s) @ self.T_lidar_vcam

    def T_L_icam(self) -> np.ndarray:
        return self.T_L_vlidar @ self.T_vlidar_icam

    def cars_in_lidar(self, k: int) -> np.ndarray:
        """(M,3) car centres in the vehicle LiDAR frame at vehicle image time k."""
        t = self.t_s(self.veh_image_us[k])
        return transform_points(inv_T(self.T_L_lidar(t)), self.boxes_L(t)[:, :3])

    def labelled(self, k: int) -> list[int]:
        """Car indices written to cooperative/label_world for vehicle frame k, in file order.

        Every car but the ego whose centre is within x in [-20, 120], |y| <= 60 m of the vehicle LiDAR:
        a superset of the evaluation range (docs/evaluation.md#range-buckets), which filters it further.
        """
        p = self.cars_in_lidar(k)
        keep = (p[:, 0] >= -20) & (p[:, 0] <= 120) & (np.abs(p[:, 1]) <= 60)
        return [i for i in range(1, len(self.cars)) if keep[i]]


def _camera(rng, width: int, height: int, f_range: tuple[float, float]) -> Camera:
    """DAIR-like intrinsics (fx ≈ fy ≈ 2180 at 1920x1080, docs/architecture.md#the-dair-v2x-c-folder), scaled to the written image size."""
    sx, sy = width / FULL_SIZE[0], height / FULL_SIZE[1]
    fx = rng.uniform(*f_range)
    fy = fx * rng.uniform(0.995, 1.005)
    cx, cy = 960 + rng.uniform(-25, 25), 540 + rng.uniform(-20, 20)
    K = np.array([[fx * sx, 0.0, cx * sx], [0.0, fy * sy, cy * sy], [0.0, 0.0, 1.0]])
    D = np.array([rng.uniform(-0.5, -0.3), rng.uniform(0.1, 0.5), rng.uniform(-2e-3, 2e-3),
                  rng.uniform(-2e-3, 2e-3), 0.0])
    return Camera(K, D, width, height)


def _vehicle_rig(seed: int, width: int, height: int) -> dict:
    """One vehicle for the whole data set (its rig never changes)."""
    rng = np.random.default_rng([seed, 1, 0])
    lidar_h = rng.uniform(1.76, 1.84)
    deg = np.pi / 180
    T_lidar_vcam = make_T(euler(rng.uniform(-1, 1) * deg, rng.uniform(1.0, 3.0) * deg, rng.uniform(-0.5, 0.5) * deg)
                          @ R_BODY_OPTICAL, [rng.uniform(0.3, 0.7), rng.uniform(-0.15, 0.15), 1.6 - lidar_h])
    T_novatel_lidar = make_T(euler(*(rng.uniform(-1, 1, 3) * [1.0, 0.5, 0.5] * deg)),
                             [rng.uniform(0.8, 1.4), rng.uniform(-0.05, 0.05), rng.uniform(0.4, 0.8)])
    return dict(veh_cam=_camera(rng, width, height, (2140, 2220)), T_lidar_vcam=T_lidar_vcam,
                T_novatel_lidar=T_novatel_lidar, lidar_height_m=float(lidar_h),
                lidar_tilt=(float(rng.uniform(-0.1, 0.1) * deg), float(rng.uniform(-0.1, 0.1) * deg)))


def _infra_rig(rng, width: int, height: int) -> dict:
    """Pole on the far corner of the crossing, camera ~6 m up looking back along road A (the vehicle's
    approach), pitched down 11-18 deg: it sees the vehicle's 50-100 m region from 10-60 m away."""
    deg = np.pi / 180
    side = 1.0 if rng.random() < 0.5 else -1.0
    xp, yp = rng.uniform(14, 22), side * rng.uniform(10.5, 12.5)
    cam_h = rng.uniform(5.6, 6.6)
    yaw = float(np.arctan2(rng.uniform(-6, 2) - yp, -rng.uniform(35, 50)))
    T_L_icam = make_T(euler(yaw, rng.uniform(11, 18) * deg, rng.uniform(-1, 1) * deg) @ R_BODY_OPTICAL,
                      np.array([xp, yp, cam_h]) + Rz(yaw) @ [0.25, rng.uniform(-0.2, 0.2), 0.0])
    T_L_vlidar = make_T(Rz(yaw + rng.uniform(-0.3, 0.3)), [xp, yp, cam_h + 0.3])
    pole = Static(np.array([xp, yp, (cam_h + 0.6) / 2, 0.4, 0.4, cam_h + 0.6, yaw]), (120, 125, 130), "infra_pole")
    return dict(inf_cam=_camera(rng, width, height, (2050, 2300)), T_L_vlidar=T_L_vlidar,
                T_vlidar_icam=inv_T(T_L_vlidar) @ T_L_icam, pole=pole)


def _statics(rng) -> list[Static]:
    """Buildings set back from the sidewalks and street lights on them: clutter for both cameras."""
    out: list[Static] = []
    greys = ((150, 155, 160), (120, 135, 150), (170, 175, 175), (90, 100, 130), (140, 150, 165), (100, 105, 110))
    edge_a, edge_b = ROAD_A_HALF_M + SIDEWALK_M, ROAD_B_HALF_M + SIDEWALK_M
    for side in (1, -1):
        for x_sign in (1, -1):  # along road A, on each side of road B
            x = edge_b + rng.uniform(0, 8)
            while x < 230:
                l, w, h = rng.uniform(12, 40), rng.uniform(10, 25), rng.uniform(6, 28)
                y = side * (edge_a + rng.uniform(1, 6) + w / 2)
                out.append(Static(np.array([x_sign * (x + l / 2), y, h / 2, l, w, h, 0.0]),
                                  greys[int(rng.integers(len(greys)))], "building"))
                x += l + rng.uniform(3, 15)
            for xs in np.arange(edge_b + rng.uniform(2, 10), 200, rng.uniform(25, 35)):
                h = rng.uniform(7, 8.5)
                out.append(Static(np.array([x_sign * xs, side * (ROAD_A_HALF_M + 1.0), h / 2, 0.25, 0.25, h, 0.0]),
                                  (95, 100, 105), "pole"))
    return out


def _stamps(rng, index: int, n: int) -> dict:
    """Integer microsecond stamps (docs/architecture.md#the-dair-v2x-c-folder): 10 Hz frames, LiDAR clocks with their own phase, infra images
    tens of ms off the vehicle's (VIC-Sync), infra ids consecutive in time (each stamp later than the last)."""
    base = BASE_STAMP_US + index * 60_000_000 + int(rng.integers(0, 20_000_000))
    k = np.arange(n, dtype=np.int64) * FRAME_US
    veh_img = base + k + rng.integers(-2000, 2001, n)
    phase_v, phase_i = (int(rng.choice([-1, 1]) * rng.integers(10_000, 50_001)) for _ in range(2))
    veh_pcd = base + k + phase_v + rng.integers(-1000, 1001, n)
    inf_img = np.empty(n, dtype=np.int64)
    for j in range(n):
        while True:
            inf_img[j] = veh_img[j] + int(rng.integers(-60_000, 60_001))
            if j == 0 or inf_img[j] > inf_img[j - 1] + 20_000:
                break
    inf_pcd = base + k + phase_i + rng.integers(-1000, 1001, n)
    return dict(base_us=int(base - 200_000), veh_image_us=veh_img, veh_pcd_us=veh_pcd,
                inf_image_us=inf_img, inf_pcd_us=inf_pcd)


def _deltas(rng, n: int) -> tuple:
    """System error offsets |delta| <= 0.3 m per pair; about 1 in 16 written as "" (zero offset)."""
    out = []
    for _ in range(n):
        if rng.random() < 0.06:
            out.append(None)
            continue
        d = rng.uniform(-0.3, 0.3, 2)
        d *= min(1.0, 0.3 / max(np.linalg.norm(d), 1e-9))
        out.append((round(float(d[0]), 4), round(float(d[1]), 4)))
    return tuple(out)


def _in_range_counts(cars: list[Car], T_L_lidar_at: list[np.ndarray], times: list[float]) -> np.ndarray:
    """(F, M) bool: car centre within the evaluation range x in [0, 100], |y| < 40 m of the vehicle LiDAR."""
    rows = []
    for T, t in zip(T_L_lidar_at, times):
        p = transform_points(inv_T(T), np.stack([c.box_L(t)[:3] for c in cars]))
        rows.append((p[:, 0] >= 0) & (p[:, 0] <= 100) & (np.abs(p[:, 1]) < 40))
    out = np.array(rows)
    out[:, 0] = False  # the ego
    return out


def _traffic(rng, ego: Car, scene_probe, times: list[float], t_span) -> list[Car]:
    """Traffic with 10-40 cars in the vehicle's evaluation range at every frame (fewer dropped at random)."""
    density = rng.uniform(0.6, 1.3)
    for _ in range(8):
        cars = make_traffic(rng, ego, t_span, density)
        inside = _in_range_counts(cars, [scene_probe(t) for t in times], times)
        while inside.sum(1).max() > 40:
            cand = np.flatnonzero(inside.any(0))
            drop = int(rng.choice(cand))
            cars.pop(drop)
            inside = np.delete(inside, drop, axis=1)
        if inside.sum(1).min() >= 10:
            return cars
        density *= 1.3
    return cars  # a sparse scene after 8 tries: accepted (never seen with the default ranges)


def build_scene(seed: int, index: int, n_frames: int, width: int, height: int) -> Scene:
    """Scene `index` of the data set made with `seed`: a pure function of its arguments."""
    rng = np.random.default_rng([seed, 0, index])
    inter = int(rng.integers(N_INTERSECTIONS))
    irng = np.random.default_rng([seed, 2, inter])   # the intersection (and its camera) is shared by batches
    T_world_L = make_T(Rz(irng.uniform(-np.pi, np.pi)),
                       [2600 + irng.uniform(-300, 300), 1700 + irng.uniform(-300, 300), 20 + irng.uniform(-2, 2)])
    infra = _infra_rig(irng, width, height)
    pole = infra.pop("pole")
    # no street light right in front of the infrastructure camera
    statics = [st for st in _statics(irng) if np.hypot(*(st.box_L[:2] - pole.box_L[:2])) > 30] + [pole]
    veh = _vehicle_rig(seed, width, height)
    stamps = _stamps(rng, index, n_frames)
    to_s = lambda us: (int(us) - stamps["base_us"]) / 1e6  # noqa: E731
    all_us = np.concatenate([stamps[k] for k in ("veh_image_us", "veh_pcd_us", "inf_image_us", "inf_pcd_us")])
    t_span = (to_s(all_us.min()) - 0.05, to_s(all_us.max()) + 0.05)
    from replay.synthetic.traffic import KINDS  # sizes of a Car
    ego_lat = -float(rng.choice([1.75, 5.25])) + float(rng.uniform(-0.15, 0.15))
    ego = Car("Car", tuple(float(rng.uniform(lo, hi)) for lo, hi in KINDS["Car"][1]), "A", ego_lat, 1,
              float(rng.uniform(-105, -82)), float(rng.uniform(3, 11)), 0.0, (200, 200, 196), ego=True)
    ego_yaw = float(rng.uniform(-0.01, 0.01))
    probe = lambda t: make_T(euler(ego_yaw, *veh["lidar_tilt"]), [ego.along(t), ego.lateral_m, veh["lidar_height_m"]])  # noqa: E731
    times = [to_s(us) for us in stamps["veh_image_us"]]
    cars = _traffic(rng, ego, probe, times, t_span)
    sun = euler(rng.uniform(-np.pi, np.pi), -rng.uniform(25, 65) * np.pi / 180, 0.0) @ [1.0, 0.0, 0.0]
    return Scene(index=index, seed=seed, intersection=inter, T_world_L=T_world_L, cars=tuple(cars),
                 statics=tuple(statics), sun_L=sun, ego_yaw_rad=ego_yaw, deltas=_deltas(rng, n_frames),
                 texture_seed=int(irng.integers(2**31)), **veh, **infra, **stamps)
