"""Node start-up errors are one clear line and exit code 2; the cores reject what cannot work (no ROS)."""
from __future__ import annotations

import subprocess
import sys

import numpy as np
import pytest

from emiff_infra_node import core as infra_core
from emiff_vehicle_node import core as vehicle_core

def test_preset_mismatch_is_one_clear_error(ros_domain, tiny_set):
    res = subprocess.run([sys.executable, "-m", "emiff_infra_node", "--ros-args", "-p",
                          f"checkpoint:={tiny_set.checkpoint}", "-p", "preset:=lite"],
                         env=ros_domain, capture_output=True, text=True, timeout=120)
    assert res.returncode == 2
    err = [l for l in res.stderr.splitlines() if l.strip()]
    assert len(err) == 1 and "preset 'lite'" in err[0] and "'tiny'" in err[0], res.stderr


def test_core_setup_errors(tiny_set, tmp_path):
    with pytest.raises(infra_core.SetupError, match="parameter wire 'int4'"):
        infra_core.parse_wire("int4", False)
    with pytest.raises(vehicle_core.SetupError, match="parameter checkpoint: .*no such checkpoint"):
        vehicle_core.load_model(str(tmp_path / "missing.pt"), "", "cpu")
    with pytest.raises(vehicle_core.SetupError, match="preset 'paper' does not match"):
        vehicle_core.load_model(str(tiny_set.checkpoint), "paper", "cpu")
    assert infra_core.parse_wire("int8-per-tensor", True).format == "emiff/v1;int8-per-tensor+zstd"


def test_extrinsic_is_float64_and_exact_at_world_scale():
    """E_i = inv(T_world_infra_camera) · T_world_vehicle_lidar with translations in the thousands of metres."""
    from emiff_core.geometry.transforms import make_T
    from replay.synthetic.scene import euler
    T_cam = make_T(euler(0.3, 0.2, -0.1), [2600.123456, 1700.654321, 21.5])
    T_lidar = make_T(euler(-1.2, 0.01, 0.0), [2641.987654, 1688.111111, 19.8])
    E = vehicle_core.extrinsic(T_cam, T_lidar)
    assert E.dtype == np.float64
    x = np.array([12.5, -3.25, 0.5, 1.0])                      # a point in vehicle_lidar
    np.testing.assert_allclose(T_cam @ (E @ x), T_lidar @ x, atol=1e-9)


def test_feature_of_another_image_size_is_a_mismatch(tiny_set):
    from emiff_core.model.config import resolve
    from msg_codec.feature_frame import FeatureFrame, encode_frame
    cfg = resolve("tiny")
    c, h, w = vehicle_core.expected_shape(cfg, (128, 192))
    assert (c, h, w) == (1, 16, 24)                            # 128/4/2, 192/4/2 (docs/model.md#fc-feature-compressor: SCR 4 = one stride-2 layer)
    frame = FeatureFrame(np.zeros((1, c, h, w), np.float32), np.eye(3), (192, 108), (1.0, 1.0), (128, 192), np.eye(4), 5)
    f = vehicle_core.decode_feature(encode_frame(frame), cfg)
    assert f.f_T.shape == (1, c, h, w) and f.img_w == 192 and f.stamp_ns == 5
    # a square image resizes to 108x108 -> pad (128, 128) for tiny, not the (128, 192) this frame claims
    other = FeatureFrame(frame.tensor, np.eye(3), (1000, 1000), (0.108, 0.108), (128, 192), np.eye(4), 5)
    with pytest.raises(vehicle_core.FeatureMismatch, match="1000x1000"):
        vehicle_core.decode_feature(encode_frame(other), cfg)
