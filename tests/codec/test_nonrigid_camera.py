"""A non-rigid camera over ROS (docs/dataset.md): pose = the rigid frame c' of the left polar
decomposition, CameraInfo r = S, so that K·S·X_c' is the released projection; through real rclpy CDR."""
from __future__ import annotations

import numpy as np
import pytest
from rclpy.serialization import deserialize_message, serialize_message
from sensor_msgs.msg import CameraInfo

from msg_codec.camera import (camera_T_world, camera_info_msg, camera_info_r, join_camera, pose_msg,
                              split_camera)
from msg_codec.errors import MessageFieldError

K = np.array([[2183.4, 0, 940.6], [0, 2329.3, 567.6], [0, 0, 1.0]])
# the released kind: M·R with det 0.81 (a second calibration folded into the "rotation")
M = np.array([[0.9, 0.0, 0.25], [0.0, 0.9, 0.1], [0.0, 0.0, 1.0]])


def cdr(msg):
    return deserialize_message(serialize_message(msg), type(msg))


def rotation(yaw: float, pitch: float) -> np.ndarray:
    cz, sz, cy, sy = np.cos(yaw), np.sin(yaw), np.cos(pitch), np.sin(pitch)
    return np.array([[cz, -sz, 0], [sz, cz, 0], [0, 0, 1]]) @ np.array([[cy, 0, sy], [0, 1, 0], [-sy, 0, cy]])


def released_camera() -> tuple[np.ndarray, np.ndarray]:
    """(T_cam_world affine, T_world_cam) of a non-rigid camera at world scale (thousands of metres)."""
    optical = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])
    R = optical @ rotation(2.1, 0.3).T
    T_cam_world = np.eye(4)
    T_cam_world[:3, :3] = M @ R
    T_cam_world[:3, 3] = M @ (-R @ np.array([2660.0, 1730.0, 19.5]))
    return T_cam_world, np.linalg.inv(T_cam_world)


def test_split_is_exact_and_the_pose_is_rigid():
    T_cam_world, T_world_cam = released_camera()
    T_world_c, S = split_camera(T_world_cam)
    R = T_world_c[:3, :3]
    np.testing.assert_allclose(R @ R.T, np.eye(3), atol=1e-12)
    assert np.linalg.det(R) == pytest.approx(1.0, abs=1e-12)
    np.testing.assert_allclose(S, S.T, atol=1e-15)
    assert np.linalg.eigvalsh(S).min() > 0 and np.linalg.det(S) == pytest.approx(0.81, abs=1e-9)
    # pixels = K·S·X_c' with X_c' = inv(T_world_c')·X_w are the released K·(A·X_w + t)
    X = np.array([[2700.0, 1735.0, 18.0, 1.0], [2650.0, 1750.0, 20.0, 1.0]]).T
    want = K @ T_cam_world[:3] @ X
    got = K @ S @ (np.linalg.inv(T_world_c) @ X)[:3]
    np.testing.assert_allclose(got[:2] / got[2], want[:2] / want[2], rtol=0, atol=1e-8)
    rebuilt = join_camera(T_world_c, S)
    np.testing.assert_allclose(rebuilt, T_world_cam, rtol=1e-13, atol=1e-9)


def test_the_messages_carry_it_through_cdr():
    _, T_world_cam = released_camera()
    T_world_c, S = split_camera(T_world_cam)
    info = cdr(camera_info_msg(K, np.zeros(5), 1920, 1080, 5, "infrastructure_camera", S))
    pose = cdr(pose_msg(T_world_c, 5))
    np.testing.assert_array_equal(camera_info_r(info), S)
    np.testing.assert_allclose(camera_T_world(info, pose), T_world_cam, rtol=1e-12, atol=1e-9)


def test_a_rigid_camera_has_identity_r_and_is_its_own_pose():
    T = np.eye(4)
    T[:3, :3], T[:3, 3] = rotation(-2.6, 0.01), [2636.19, 1745.02, 21.44]
    T_world_c, S = split_camera(T)
    assert np.array_equal(S, np.eye(3))
    np.testing.assert_allclose(T_world_c, T, rtol=0, atol=1e-9)
    info = cdr(camera_info_msg(K, np.zeros(5), 10, 10, 0, "c", S))
    assert np.array_equal(np.reshape(info.r, (3, 3)), np.eye(3))
    assert np.array_equal(camera_info_r(CameraInfo()), np.eye(3))     # r never set: rigid


@pytest.mark.parametrize("A, said", [
    (np.diag([1.0, 1.0, -1.0]), "det"),                          # reflection
    (np.array([[1.0, 0, 0], [0, 1, 0], [1, 0, 0]]), "det"),     # singular
    (np.array([[1.0, 0, 0], [0, np.nan, 0], [0, 0, 1]]), "finite"),
])
def test_unusable_cameras_are_refused(A, said):
    T = np.eye(4)
    T[:3, :3] = A
    with pytest.raises(MessageFieldError, match=said):
        split_camera(T)


def test_camera_info_r_must_be_a_polar_factor():
    info = camera_info_msg(K, np.zeros(5), 10, 10, 0, "c")
    for bad in ([[1, 0.2, 0], [0, 1, 0], [0, 0, 1]], [[1, 0, 0], [0, -1, 0], [0, 0, 1]],
                [[1, 0, 0], [0, float("nan"), 0], [0, 0, 1]]):
        info.r = np.array(bad, dtype=float).ravel()
        with pytest.raises(MessageFieldError, match="CameraInfo r"):
            camera_info_r(cdr(info))
    with pytest.raises(MessageFieldError, match="camera S"):
        camera_info_msg(K, np.zeros(5), 10, 10, 0, "c", np.diag([1.0, 1.0, -1.0]))
