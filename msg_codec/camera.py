"""CameraInfo, PoseStamped and stamps <-> plain numpy (docs/architecture.md#topics-frames-and-stamps, topic table).

Stamps are integer nanoseconds everywhere in the project (docs/architecture.md#stamps-and-determinism); builtin_interfaces/Time is (int32 sec,
uint32 nanosec). Poses are float64 end to end (world translations are in the thousands of metres).

The quaternion helpers are re-stated here because msg_codec must not import emiff_core; they follow the same
convention as emiff_core/geometry/transforms.py: (x, y, z, w), w >= 0.

Non-rigid cameras (docs/dataset.md): a released camera calibration may map world -> camera with a 3x3 part
A that is not a rotation (the infrastructure camera has det ~0.81). A PoseStamped holds only a rigid pose,
so `split_camera` takes the left polar decomposition A = S·R (S = (A·Aᵀ)^½ symmetric positive definite, R a
rotation): `…/camera/pose` is the rigid frame c' with X_c' = R·X_w + S⁻¹·t, and CameraInfo `r` carries S
row-major, so that pixels = K·S·X_c' are the released projection. `join_camera` rebuilds the exact affine
T_world<-camera from the two messages. Where S is the identity to 1e-5 (a rigid calibration), r is I and
c' is the camera itself.
"""
from __future__ import annotations

import numpy as np
from builtin_interfaces.msg import Time
from geometry_msgs.msg import PoseStamped
from sensor_msgs.msg import CameraInfo

from msg_codec.errors import MessageFieldError

NS_PER_S = 1_000_000_000
_INT32 = (-2**31, 2**31 - 1)
# What a node accepts from the wire (docs/reliability.md): positions within 10,000 km of the world origin
# (DAIR-V2X world translations are thousands of metres), focal lengths and principal point within 1e6 pixels.
MAX_POSITION_M = 1e7
MAX_PIXELS = 1e6


# ---- stamps ------------------------------------------------------------------------------------------------------
def ns_to_stamp(ns: int) -> Time:
    """Integer ns -> builtin_interfaces/Time (nanosec in [0, 1e9), sec may be negative)."""
    ns = int(ns)
    sec, nanosec = divmod(ns, NS_PER_S)
    if not _INT32[0] <= sec <= _INT32[1]:
        raise MessageFieldError(f"stamp {ns} ns: sec {sec} outside int32 {_INT32}")
    return Time(sec=sec, nanosec=nanosec)


def stamp_to_ns(t: Time) -> int:
    """builtin_interfaces/Time -> integer ns (exact)."""
    return int(t.sec) * NS_PER_S + int(t.nanosec)


# ---- rotations -------------------------------------------------------------------------------------------------------
def nearest_rotation(R: np.ndarray) -> np.ndarray:
    """Closest proper rotation to R (Frobenius norm, by SVD): a quaternion needs a true rotation. Only the
    rigid part of a pose goes through it; a non-rigid camera is split first (split_camera)."""
    R = np.asarray(R, dtype=np.float64)
    if R.shape != (3, 3) or not np.isfinite(R).all():
        raise MessageFieldError(f"rotation: expected finite (3, 3), got {R.shape} {R.ravel().tolist()}")
    U, _, Vt = np.linalg.svd(R)
    D = np.diag([1.0, 1.0, np.sign(np.linalg.det(U @ Vt))])
    return U @ D @ Vt


def rotation_to_quat(R: np.ndarray) -> np.ndarray:
    """(3, 3) rotation -> unit quaternion (x, y, z, w), w >= 0. R is orthonormalised (SVD) first."""
    R = nearest_rotation(R)
    # Shepperd: take the largest of 4w^2, 4x^2, 4y^2, 4z^2 as the divisor, for stability
    d = np.array([np.trace(R), R[0, 0], R[1, 1], R[2, 2]])
    k = int(np.argmax([d[0], 2 * d[1] - d[0], 2 * d[2] - d[0], 2 * d[3] - d[0]]))
    if k == 0:
        s = 2 * np.sqrt(1 + d[0])
        q = [(R[2, 1] - R[1, 2]) / s, (R[0, 2] - R[2, 0]) / s, (R[1, 0] - R[0, 1]) / s, s / 4]
    elif k == 1:
        s = 2 * np.sqrt(1 + R[0, 0] - R[1, 1] - R[2, 2])
        q = [s / 4, (R[0, 1] + R[1, 0]) / s, (R[0, 2] + R[2, 0]) / s, (R[2, 1] - R[1, 2]) / s]
    elif k == 2:
        s = 2 * np.sqrt(1 + R[1, 1] - R[0, 0] - R[2, 2])
        q = [(R[0, 1] + R[1, 0]) / s, s / 4, (R[1, 2] + R[2, 1]) / s, (R[0, 2] - R[2, 0]) / s]
    else:
        s = 2 * np.sqrt(1 + R[2, 2] - R[0, 0] - R[1, 1])
        q = [(R[0, 2] + R[2, 0]) / s, (R[1, 2] + R[2, 1]) / s, s / 4, (R[1, 0] - R[0, 1]) / s]
    q = np.array(q, dtype=np.float64)
    q /= np.linalg.norm(q)
    return -q if q[3] < 0 else q


def quat_to_rotation(q: np.ndarray) -> np.ndarray:
    """Quaternion (x, y, z, w), normalised here -> (3, 3) rotation."""
    q = np.asarray(q, dtype=np.float64)
    n = np.linalg.norm(q)
    if q.shape != (4,) or not np.isfinite(q).all() or n < 1e-9:
        raise MessageFieldError(f"quaternion {q.tolist()}: expected 4 finite values with non-zero norm")
    x, y, z, w = q / n
    return np.array([
        [1 - 2 * (y * y + z * z), 2 * (x * y - z * w), 2 * (x * z + y * w)],
        [2 * (x * y + z * w), 1 - 2 * (x * x + z * z), 2 * (y * z - x * w)],
        [2 * (x * z - y * w), 2 * (y * z + x * w), 1 - 2 * (x * x + y * y)],
    ])


# ---- non-rigid cameras ---------------------------------------------------------------------------------------------
RIGID_TOL = 1e-5   # |S - I| below this: a rigid calibration, r = I


def split_camera(T_world_cam: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Affine (4, 4) T_world<-camera as released -> (rigid (4, 4) T_world<-c', S (3, 3)), see the module doc.

    Raises MessageFieldError for a non-finite, singular or reflecting camera map."""
    T = np.asarray(T_world_cam, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise MessageFieldError(f"camera pose T: expected finite (4, 4), got {T.shape}")
    if not np.linalg.det(T[:3, :3]) > 1e-9:
        raise MessageFieldError(f"camera pose T: 3x3 part has det {np.linalg.det(T[:3, :3]):.3g}; expected > 0")
    T_cam_world = np.linalg.inv(T)
    A, t = T_cam_world[:3, :3], T_cam_world[:3, 3]                # X_c = A·X_w + t
    U, sigma, Vt = np.linalg.svd(A)
    S = U @ np.diag(sigma) @ U.T                                  # (A·Aᵀ)^½
    R = U @ Vt                                                    # proper: det A > 0
    if np.abs(S - np.eye(3)).max() < RIGID_TOL:
        S = np.eye(3)
    T_c_world = np.eye(4)
    T_c_world[:3, :3], T_c_world[:3, 3] = R, np.linalg.solve(S, t)
    T_world_c = np.eye(4)
    T_world_c[:3, :3], T_world_c[:3, 3] = R.T, -R.T @ T_c_world[:3, 3]
    return T_world_c, 0.5 * (S + S.T)


def join_camera(T_world_c: np.ndarray, S: np.ndarray) -> np.ndarray:
    """(rigid T_world<-c' from the pose message, S from CameraInfo r) -> affine (4, 4) T_world<-camera."""
    T_c_world = np.linalg.inv(np.asarray(T_world_c, dtype=np.float64))
    T_cam_world = np.eye(4)
    T_cam_world[:3, :] = np.asarray(S, dtype=np.float64) @ T_c_world[:3, :]   # X_c = S·X_c'
    return np.linalg.inv(T_cam_world)


# ---- PoseStamped -----------------------------------------------------------------------------------------------------
def pose_msg(T: np.ndarray, stamp_ns: int, frame_id: str = "world") -> PoseStamped:
    """(4, 4) rigid T_frame<-child -> PoseStamped (the child's pose in `frame_id`). The rotation goes through
    nearest_rotation (a no-op for a true rotation); a camera's affine pose goes through split_camera first."""
    T = np.asarray(T, dtype=np.float64)
    if T.shape != (4, 4) or not np.isfinite(T).all():
        raise MessageFieldError(f"pose T: expected finite (4, 4), got {T.shape}")
    msg = PoseStamped()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    p, o = msg.pose.position, msg.pose.orientation
    p.x, p.y, p.z = (float(v) for v in T[:3, 3])
    o.x, o.y, o.z, o.w = (float(v) for v in rotation_to_quat(T[:3, :3]))
    return msg


def pose_to_T(msg: PoseStamped) -> np.ndarray:
    """PoseStamped -> (4, 4) float64 (quaternion normalised; translation bit-exact)."""
    p, o = msg.pose.position, msg.pose.orientation
    t = np.array([p.x, p.y, p.z], dtype=np.float64)
    if not np.isfinite(t).all() or np.abs(t).max() > MAX_POSITION_M:
        raise MessageFieldError(f"pose position {t.tolist()}: expected finite values within {MAX_POSITION_M:g} m")
    T = np.eye(4, dtype=np.float64)
    T[:3, :3] = quat_to_rotation(np.array([o.x, o.y, o.z, o.w]))
    T[:3, 3] = t
    return T


# ---- CameraInfo --------------------------------------------------------------------------------------------------------
def camera_info_msg(K: np.ndarray, D: np.ndarray, width: int, height: int, stamp_ns: int,
                    frame_id: str, S: np.ndarray | None = None) -> CameraInfo:
    """K (3, 3), D (plumb_bob: k1 k2 p1 p2 k3, DAIR `cam_D`), image size -> CameraInfo with P = [K 0] and
    r = S (the residual of a non-rigid camera, split_camera), identity by default."""
    K = np.asarray(K, dtype=np.float64)
    D = np.asarray(D, dtype=np.float64).ravel()
    if K.shape != (3, 3) or not np.isfinite(K).all():
        raise MessageFieldError(f"camera K: expected finite (3, 3), got {K.shape} {K.ravel().tolist()}")
    if D.size != 5 or not np.isfinite(D).all():
        raise MessageFieldError(f"camera D {D.tolist()}: plumb_bob expects 5 finite values (k1 k2 p1 p2 k3)")
    if not (0 < int(width) < 2**32 and 0 < int(height) < 2**32):
        raise MessageFieldError(f"camera size {width}x{height}: expected positive uint32")
    msg = CameraInfo()
    msg.header.stamp = ns_to_stamp(stamp_ns)
    msg.header.frame_id = frame_id
    msg.width, msg.height = int(width), int(height)
    msg.distortion_model = "plumb_bob"
    msg.d = D.tolist()
    msg.k = K.ravel()
    S = np.eye(3) if S is None else np.asarray(S, dtype=np.float64)
    msg.r = _check_r(S, "camera S").ravel()
    msg.p = np.hstack([K, np.zeros((3, 1))]).ravel()
    return msg


def camera_info_arrays(msg: CameraInfo) -> tuple[np.ndarray, np.ndarray, int, int]:
    """CameraInfo -> (K (3, 3) float64, D (n,) float64, width, height)."""
    K = np.array(msg.k, dtype=np.float64).reshape(3, 3)
    D = np.array(msg.d, dtype=np.float64)
    if not np.isfinite(K).all() or not np.isfinite(D).all():
        raise MessageFieldError(f"CameraInfo k {K.ravel().tolist()} / d {D.tolist()}: expected finite values")
    if K[2, 2] == 0:
        raise MessageFieldError(f"CameraInfo k {K.ravel().tolist()}: all zero (uncalibrated camera)")
    fx, fy, cx, cy = K[0, 0], K[1, 1], K[0, 2], K[1, 2]
    if abs(K[2, 2] - 1) > 1e-6 or not (0 < fx <= MAX_PIXELS and 0 < fy <= MAX_PIXELS) or max(abs(cx), abs(cy)) > MAX_PIXELS:
        raise MessageFieldError(f"CameraInfo k {K.ravel().tolist()}: expected fx, fy in (0, {MAX_PIXELS:g}], "
                                f"|cx|, |cy| <= {MAX_PIXELS:g} and k[8] = 1")
    if not (0 < msg.width and 0 < msg.height):
        raise MessageFieldError(f"CameraInfo size {msg.width}x{msg.height}: expected a positive width and height")
    return K, D, int(msg.width), int(msg.height)


def _check_r(S: np.ndarray, what: str) -> np.ndarray:
    """S (3, 3) must be finite, symmetric and positive definite (a left polar factor)."""
    if S.shape != (3, 3) or not np.isfinite(S).all():
        raise MessageFieldError(f"{what} {S.ravel().tolist()}: expected 9 finite values")
    if np.abs(S - S.T).max() > 1e-9 * max(1.0, np.abs(S).max()) or not np.linalg.eigvalsh(S).min() > 1e-9:
        raise MessageFieldError(f"{what} {S.ravel().tolist()}: expected a symmetric positive definite 3x3 "
                                "(identity for a rigid camera)")
    return S


def camera_info_r(msg: CameraInfo) -> np.ndarray:
    """CameraInfo r -> S (3, 3) float64: the non-rigid residual of the camera (identity when rigid).
    An all-zero r (a CameraInfo whose r was never set) is read as the identity."""
    r = np.array(msg.r, dtype=np.float64)
    if r.size == 9 and not r.any():
        return np.eye(3)
    return _check_r(np.array(msg.r, dtype=np.float64).reshape(3, 3), "CameraInfo r")


def camera_T_world(info: CameraInfo, pose: PoseStamped) -> np.ndarray:
    """The exact affine T_world<-camera (4, 4) from a camera's CameraInfo (r) and its pose message."""
    return join_camera(pose_to_T(pose), camera_info_r(info))
