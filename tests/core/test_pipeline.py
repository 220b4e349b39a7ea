"""Data pipeline: resize/pad/normalise as docs/model.md#input-and-schedule, the synchronised flip against the
projection rule of docs/model.md#voxel-fusion, the GT range filter, filter_empty_gt redraws, collate, and checkpoints."""
from __future__ import annotations

import cv2
import numpy as np
import pytest
import torch
from torch import nn

from emiff_core.checkpoint import CheckpointError, export_checkpoint, load_checkpoint, save_checkpoint
from emiff_core.data.pipeline import (MEAN_RGB, STD_RGB, ImageError, PairDataset, apply_pipeline, keep_ratio_size,
                                      make_collate, pad_stack, prepare_image, range_filter,
                                      resize_normalize, sample_train_target)
from emiff_core.data.types import CameraCalib, PairSample
from emiff_core.geometry.transforms import inv_T, project
from emiff_core.model.config import resolve

# vehicle_lidar (x fwd, y left, z up) -> camera optical (x right, y down, z fwd), camera 1.5 m up
R_LIDAR_TO_CAM = np.array([[0.0, -1.0, 0.0], [0.0, 0.0, -1.0], [1.0, 0.0, 0.0]])


def _E(t=(0.0, 1.5, 0.0)) -> np.ndarray:
    E = np.eye(4)
    E[:3, :3] = R_LIDAR_TO_CAM
    E[:3, 3] = t
    return E


def _pair(tmp_path, name: str, boxes: np.ndarray, w=384, h=216, spot=True) -> PairSample:
    """A pair whose images are black with a white disc at the first box centre's pixel."""
    K = np.array([[200.0, 0, w / 2 - 7], [0, 200.0, h / 2 + 3], [0, 0, 1]])
    E_v, E_i = _E(), _E((1.0, 1.5, -2.0))
    T_wl = np.eye(4)
    paths = []
    for side, E in (("veh", E_v), ("inf", E_i)):
        img = np.zeros((h, w, 3), np.uint8)
        if spot and len(boxes):
            uv, _ = project(K, E, boxes[:1, :3])
            cv2.circle(img, (int(round(uv[0, 0] - 0.5)), int(round(uv[0, 1] - 0.5))), 6, (255, 255, 255), -1)
        p = tmp_path / f"{name}_{side}.png"  # lossless, so the disc's centroid is exact
        cv2.imwrite(str(p), img)
        paths.append(p)
    cams = [CameraCalib(K, np.zeros(5), w, h, T_wl @ inv_T(E)) for E in (E_v, E_i)]
    return PairSample(name, name, paths[0], paths[1], 0, 0, cams[0], cams[1], T_wl, (0.0, 0.0),
                      np.zeros((len(boxes), 8, 3)), np.asarray(boxes, float), tuple("Car" for _ in boxes))


def _centroid(img: torch.Tensor) -> np.ndarray:
    """(3, H, W) normalised -> (u, v) centroid of the bright pixels, continuous pixel coordinates."""
    red = img[0].numpy() * STD_RGB[0] + MEAN_RGB[0]
    ys, xs = np.nonzero(red > 127)
    wts = red[ys, xs]
    return np.array([(xs * wts).sum() / wts.sum() + 0.5, (ys * wts).sum() / wts.sum() + 0.5])


def _pixel_by_view_rule(box: np.ndarray, K, E, scale, img_w, flip: bool) -> np.ndarray:
    """The voxel projection's rule (docs/model.md#voxel-fusion): un-flip (y -> -y), project with K·E, scale, u -> img_w - u."""
    c = box[:3].copy()
    if flip:
        c[1] = -c[1]
    uv, depth = project(K, E, c[None])
    assert depth[0] > 0
    u, v = uv[0, 0] * scale[0], uv[0, 1] * scale[1]
    return np.array([img_w - u if flip else u, v])


@pytest.mark.parametrize("flip", [False, True])
def test_sync_flip_keeps_boxes_on_the_image(tmp_path, flip):
    cfg = resolve("tiny")
    box = np.array([[20.0, 4.0, -0.5, 4.0, 1.8, 1.5, 0.3]])
    pair = _pair(tmp_path, "p", box)
    s = apply_pipeline(pair, cfg, flip=flip, target=(192, 108), filter_gt=True)
    assert s.flip is flip
    np.testing.assert_allclose(s.gt_boxes[0, [1, 6]], [-4.0, -0.3] if flip else [4.0, 0.3])
    for img, K, E, scale in ((s.veh_img, s.K_v, s.E_v, s.veh_scale), (s.inf_img, s.K_i, s.E_i, s.inf_scale)):
        want = _pixel_by_view_rule(s.gt_boxes[0], K, E, scale, img.shape[2], flip)
        got = _centroid(img)
        np.testing.assert_allclose(got, want, atol=0.75)
    # the disc is off-centre, so the flipped and unflipped positions really differ
    plain = _pixel_by_view_rule(box[0], s.K_v, s.E_v, s.veh_scale, s.veh_img.shape[2], False)
    assert abs(plain[0] - (s.veh_img.shape[2] - plain[0])) > 10


def test_test_resize_pad_and_normalisation():
    cfg = resolve("paper")
    bgr = np.zeros((1080, 1920, 3), np.uint8)
    bgr[:] = (10, 20, 30)  # B, G, R
    x, scale, img_w, pad_hw = prepare_image(bgr, cfg)
    assert tuple(x.shape) == (1, 3, 544, 960) and pad_hw == (544, 960)   # 960x540 padded to /32 (docs/model.md#input-and-schedule)
    assert scale == (0.5, 0.5) and img_w == 960
    want = (np.array([30.0, 20.0, 10.0]) - [123.675, 116.28, 103.53]) / [58.395, 57.12, 57.375]  # RGB order
    np.testing.assert_allclose(x[0, :, 100, 100].numpy(), want, rtol=1e-5)
    np.testing.assert_allclose(x[0, :, 539, 959].numpy(), want, rtol=1e-5)
    assert torch.count_nonzero(x[0, :, 540:, :]) == 0                   # pad bottom/right with 0


def test_prepare_image_same_bits_as_the_plain_formula():
    """The in-place normalise into the padded buffer == numpy's (rgb - mean) / std, padded, bit for bit,
    and == resize_normalize + pad_stack (what training's collate does), for a plain and a flipped view."""
    cfg = resolve("lite")
    bgr = np.random.default_rng(1).integers(0, 256, (540, 960, 3), dtype=np.uint8)
    x, scale, img_w, (H, W) = prepare_image(bgr, cfg)
    small = cv2.resize(bgr, (320, 180), interpolation=cv2.INTER_LINEAR)
    plain = ((small[:, :, ::-1].astype(np.float32) - MEAN_RGB) / STD_RGB).transpose(2, 0, 1)
    want = np.zeros((1, 3, H, W), np.float32)
    want[0, :, :180, :320] = plain
    assert (H, W, img_w) == (192, 320, 320)
    np.testing.assert_array_equal(x.numpy(), want)
    img, _, w = resize_normalize(bgr, tuple(cfg.image_size), flip=False)
    assert torch.equal(pad_stack([img], cfg.pad_divisor), x) and w == 320
    flipped, _, _ = resize_normalize(bgr, tuple(cfg.image_size), flip=True)
    small_f = cv2.resize(cv2.flip(bgr, 1), (320, 180), interpolation=cv2.INTER_LINEAR)
    np.testing.assert_array_equal(
        flipped.numpy(), ((small_f[:, :, ::-1].astype(np.float32) - MEAN_RGB) / STD_RGB).transpose(2, 0, 1))


def test_prepare_image_jpeg_bytes_and_bad_bytes():
    cfg = resolve("tiny")
    bgr = np.random.default_rng(0).integers(0, 255, (216, 384, 3), dtype=np.uint8)
    ok, jpg = cv2.imencode(".jpg", bgr)
    a = prepare_image(jpg.tobytes(), cfg)[0]
    b = prepare_image(cv2.imdecode(jpg, cv2.IMREAD_COLOR), cfg)[0]
    assert tuple(a.shape) == (1, 3, 128, 192) and torch.equal(a, b)
    with pytest.raises(ImageError, match="do not decode"):
        prepare_image(b"not a jpeg", cfg)
    with pytest.raises(ImageError, match="expected uint8"):
        prepare_image(np.zeros((10, 10), np.float32), cfg)


def test_train_scale_range_mode():
    rng = np.random.default_rng(0)
    draws = np.array([sample_train_target(rng, ((912, 513), (1008, 567))) for _ in range(3000)])
    assert draws[:, 0].min() == 912 and draws[:, 0].max() == 1008
    assert draws[:, 1].min() == 513 and draws[:, 1].max() == 567
    # keep ratio: the tighter edge wins (scale = min(long/1920, short/1080), docs/model.md#input-and-schedule)
    assert keep_ratio_size(1920, 1080, (1008, 513)) == (912, 513)
    assert keep_ratio_size(1920, 1080, (912, 567)) == (912, 513)
    assert keep_ratio_size(1920, 1080, (1008, 567)) == (1008, 567)


def test_range_filter_strict_and_yaw_wrap():
    b = np.zeros((5, 7))
    b[:, 3:6] = 1
    b[:, 0] = [0.0, 0.01, 92.16, 50.0, 50.0]
    b[:, 1] = [0.0, 0.0, 0.0, 39.68, -39.6]
    b[:, 6] = [0, 4.0, 0, 0, -4.0]
    out = range_filter(b)
    np.testing.assert_allclose(out[:, 0], [0.01, 50.0])
    np.testing.assert_allclose(out[:, 6], [4.0 - 2 * np.pi, -4.0 + 2 * np.pi])


def test_dataset_redraws_empty_frames_and_is_keyed(tmp_path):
    cfg = resolve("tiny")
    empty = _pair(tmp_path, "empty", np.array([[95.0, 0, 0, 4, 2, 1.5, 0]]), spot=False)  # out of range
    full = _pair(tmp_path, "full", np.array([[20.0, 4.0, -0.5, 4.0, 1.8, 1.5, 0.3]]))
    ds = PairDataset([empty, full], cfg, train=True, seed=3, repeat=2)
    assert len(ds) == 4
    items = [ds[i] for i in range(4)]
    assert {s.vehicle_id for s in items} == {"full"}                     # filter_empty_gt redraws
    again = [ds[i] for i in range(4)]
    assert [(s.flip, s.veh_scale) for s in items] == [(s.flip, s.veh_scale) for s in again]
    draws = set()
    for e in range(6):
        ds.set_epoch(e)
        draws |= {(ds[1].flip, ds[1].veh_img.shape[2]) for _ in range(1)}
    assert len(draws) > 1                                                # epochs draw anew
    test_ds = PairDataset([empty], cfg, train=False)
    assert test_ds[0].gt_boxes.shape == (1, 7) and test_ds[0].flip is False


def test_collate_pads_to_the_batch_and_builds_views(tmp_path):
    cfg = resolve("tiny")
    pair = _pair(tmp_path, "p", np.array([[20.0, 4.0, -0.5, 4.0, 1.8, 1.5, 0.3]]))
    a = apply_pipeline(pair, cfg, flip=False, target=(184, 104), filter_gt=True)
    b = apply_pipeline(pair, cfg, flip=True, target=(200, 112), filter_gt=True)
    batch = make_collate(cfg.pad_divisor)([a, b])
    assert tuple(batch.veh_img.shape) == (2, 3, 128, 224)
    assert batch.veh.pad_hw == (128, 224) and batch.inf.pad_hw == (128, 224)
    assert batch.veh.flip.tolist() == [False, True]
    assert batch.veh.img_w.tolist() == [a.veh_img.shape[2], b.veh_img.shape[2]]
    np.testing.assert_allclose(batch.veh.scale[1].numpy(), b.veh_scale, rtol=1e-6)
    np.testing.assert_allclose(batch.inf.E[0].numpy(), pair.E_i, atol=1e-6)
    assert torch.count_nonzero(batch.veh_img[0, :, :, a.veh_img.shape[2]:]) == 0
    assert [g.shape for g in batch.gt_boxes] == [(1, 7), (1, 7)]


class _Net(nn.Module):
    def __init__(self):
        super().__init__()
        self.conv = nn.Conv2d(3, 4, 3)
        self.bn = nn.BatchNorm2d(4)


def test_checkpoint_round_trip_weights_only_and_fp16(tmp_path):
    cfg = resolve("tiny", "emiff_b")
    net = _Net()
    net.bn.running_mean.uniform_()
    net.bn.num_batches_tracked += 7
    extra = {"step": 12, "optimizer": torch.optim.AdamW(net.parameters()).state_dict()}
    save_checkpoint(tmp_path / "a.pt", net, cfg, extra)
    blob = torch.load(tmp_path / "a.pt", weights_only=True)                 # plain tensors + dicts only
    assert blob["config"]["variant"] == "emiff_b"
    cfg2, state, extra2 = load_checkpoint(tmp_path / "a.pt")
    assert cfg2 == cfg and extra2["step"] == 12
    assert all(torch.equal(state[k], v) for k, v in net.state_dict().items())
    save_checkpoint(tmp_path / "h.pt", net, cfg, half=True)
    assert torch.load(tmp_path / "h.pt", weights_only=True)["model"]["conv.weight"].dtype == torch.float16
    _, state_h, _ = load_checkpoint(tmp_path / "h.pt")
    back = _Net()
    back.load_state_dict(state_h)
    assert back.conv.weight.dtype == torch.float32 and state_h["bn.num_batches_tracked"] == 7
    torch.testing.assert_close(back.conv.weight, net.conv.weight, atol=1e-3, rtol=1e-3)
    assert (tmp_path / "h.pt").stat().st_size < (tmp_path / "a.pt").stat().st_size
    export_checkpoint(tmp_path / "a.pt", tmp_path / "ship.pt")                # optimizer dropped, fp16
    blob = torch.load(tmp_path / "ship.pt", weights_only=True)
    assert blob["storage"] == "fp16" and "optimizer" not in blob["extra"] and blob["extra"]["step"] == 12
    cfg3, state3, _ = load_checkpoint(tmp_path / "ship.pt")
    assert cfg3 == cfg and state3["conv.weight"].dtype == torch.float32


def test_checkpoint_errors(tmp_path):
    with pytest.raises(CheckpointError, match="no such checkpoint"):
        load_checkpoint(tmp_path / "missing.pt")
    (tmp_path / "junk.pt").write_bytes(b"\x80\x02junk")
    with pytest.raises(CheckpointError, match="weights_only"):
        load_checkpoint(tmp_path / "junk.pt")
    torch.save({"model": {}}, tmp_path / "other.pt")
    with pytest.raises(CheckpointError, match="not an EMIFF checkpoint"):
        load_checkpoint(tmp_path / "other.pt")
