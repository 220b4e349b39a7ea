"""Rotated BEV / 3D IoU (emiff_core/geometry/iou.py) against hand values and the literal clip of the reference."""
from __future__ import annotations

import math

import numpy as np
import pytest

from emiff_core.geometry.boxes import corners_dair, corners_mmdet3d
from emiff_core.geometry.iou import (PERM_DAIR, PERM_MMDET3D, bev_iou, iou_3d, iou_corners, paired_iou_corners,
                                     quad_intersection_area)

from tests.core.eval_reference import box_iou


def box(x=0.0, y=0.0, z=0.0, l=4.0, w=2.0, h=1.5, yaw=0.0):
    return np.array([[x, y, z, l, w, h, yaw]])


@pytest.mark.parametrize("yaw", [0.0, 0.3, math.pi / 2, -2.0])
def test_identical_boxes_give_one(yaw):
    a = box(12.0, -3.0, -1.0, 4.3, 1.8, 1.6, yaw)
    assert bev_iou(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(a, a)[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_identical_boxes_far_from_origin_give_one():
    # world-sized coordinates: the tolerance scales, an exact copy still overlaps fully
    a = box(2636.19, 1745.02, 21.4, 4.5, 1.9, 1.5, 0.7)
    assert bev_iou(a, a)[0, 0] == pytest.approx(1.0, abs=1e-9)


def test_disjoint_and_touching_boxes_give_zero():
    a = box()
    assert bev_iou(a, box(x=10.0))[0, 0] == 0.0
    assert bev_iou(a, box(x=4.0))[0, 0] == pytest.approx(0.0, abs=1e-9)     # shares the edge x = 2
    assert iou_3d(a, box(z=1.5))[0, 0] == pytest.approx(0.0, abs=1e-12)     # stacked: faces touch


def test_half_length_offset_is_one_third():
    # overlap 2x2 = 4 of 8 + 8 - 4 = 12
    assert bev_iou(box(), box(x=2.0))[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    assert iou_3d(box(), box(x=2.0))[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_rotated_90_degrees():
    sq = box(l=2.0, w=2.0)
    assert bev_iou(sq, box(l=2.0, w=2.0, yaw=math.pi / 2))[0, 0] == pytest.approx(1.0, abs=1e-12)
    # 4x2 against itself turned by 90 degrees about its centre: a 2x2 overlap, union 12
    assert bev_iou(box(), box(yaw=math.pi / 2))[0, 0] == pytest.approx(1 / 3, abs=1e-12)
    # same physical box with yaw + pi: identical
    assert bev_iou(box(yaw=0.4), box(yaw=0.4 + math.pi))[0, 0] == pytest.approx(1.0, abs=1e-12)


def test_square_rotated_45_degrees():
    # 2x2 square vs itself at 45 degrees: the overlap is a regular octagon of area 8(sqrt2 - 1)
    inter = 8 * (math.sqrt(2) - 1)
    want = inter / (8 - inter)
    assert bev_iou(box(l=2.0, w=2.0), box(l=2.0, w=2.0, yaw=math.pi / 4))[0, 0] == pytest.approx(want, abs=1e-12)


def test_height_overlap_3d():
    a, b = box(h=2.0), box(z=1.0, h=2.0)        # half the height shared: 8*1 / (16 + 16 - 8)
    assert bev_iou(a, b)[0, 0] == pytest.approx(1.0, abs=1e-12)
    assert iou_3d(a, b)[0, 0] == pytest.approx(1 / 3, abs=1e-12)


def test_contained_box():
    a, b = box(l=4.0, w=2.0), box(x=0.5, l=2.0, w=1.0, yaw=0.2)
    assert bev_iou(a, b)[0, 0] == pytest.approx(2.0 / 8.0, abs=1e-12)


def test_all_pairs_shape_and_symmetry():
    rng = np.random.default_rng(3)
    a = np.column_stack([rng.uniform(0, 8, (5, 2)), np.zeros(5), rng.uniform(2, 5, 5), rng.uniform(1, 2, 5),
                         np.ones(5), rng.uniform(-3, 3, 5)])
    b = a[:3] + np.array([0.3, -0.2, 0, 0, 0, 0, 0.1])
    m = bev_iou(a, b)
    assert m.shape == (5, 3)
    np.testing.assert_allclose(m, bev_iou(b, a).T, atol=1e-12)
    assert bev_iou(a, np.zeros((0, 7))).shape == (5, 0)


def test_winding_does_not_matter():
    q = np.array([[[0, 0], [4, 0], [4, 2], [0, 2]]], float)
    r = np.array([[[2, 1], [6, 1], [6, 3], [2, 3]]], float)
    assert quad_intersection_area(q, r)[0] == pytest.approx(2.0)
    assert quad_intersection_area(q[:, ::-1], r[:, ::-1])[0] == pytest.approx(2.0)


def test_permutations_make_the_bottom_face_ccw():
    b = box(5.0, 1.0, -1.0, 4.0, 2.0, 1.5, 0.8)
    for c in (corners_dair(b)[0][list(PERM_DAIR)], corners_mmdet3d(b)[0][list(PERM_MMDET3D)]):
        q = c[:4, :2]
        signed = 0.5 * np.sum(q[:, 0] * np.roll(q[:, 1], -1) - np.roll(q[:, 0], -1) * q[:, 1])
        assert signed > 0                                  # counter-clockwise
        assert np.allclose(c[4:, :2], c[:4, :2]) and (c[4:, 2] > c[:4, 2]).all()   # 4-7 above 0-3


def test_vectorised_equals_literal_clip_on_general_position_pairs():
    rng = np.random.default_rng(7)
    n = 400
    a = np.column_stack([rng.uniform(0, 3, (n, 2)), rng.normal(-1, 0.3, n), rng.uniform(3, 5, n),
                         rng.uniform(1.5, 2.2, n), rng.uniform(1.3, 2.0, n), rng.uniform(-np.pi, np.pi, n)])
    b = a + np.column_stack([rng.normal(0, 1.0, (n, 2)), rng.normal(0, 0.3, n), rng.normal(0, 0.3, (n, 3)),
                             rng.normal(0, 0.8, n)])
    ca, cb = corners_dair(a)[:, list(PERM_DAIR)], corners_mmdet3d(b)[:, list(PERM_MMDET3D)]
    got3, gotb = paired_iou_corners(ca, cb)
    want = np.array([box_iou(ca[i].tolist(), cb[i].tolist()) for i in range(n)])
    assert (want[:, 1] > 0).sum() > n // 2                 # most pairs overlap: the test is not vacuous
    np.testing.assert_allclose(got3, want[:, 0], atol=1e-10)
    np.testing.assert_allclose(gotb, want[:, 1], atol=1e-10)
    full3, fullb = iou_corners(ca[:20], cb[:20])           # the all-pairs path agrees with the paired one
    np.testing.assert_allclose(np.diag(fullb), gotb[:20], atol=1e-12)
    np.testing.assert_allclose(np.diag(full3), got3[:20], atol=1e-12)


def test_exact_copies_true_iou_where_the_literal_clip_is_ill_defined():
    # Documented difference (iou.py docstring): on an exact copy every vertex lies on a clip edge, so the
    # official strict-`>` clip gives rounding-dependent values (0, 0.86, 1.03, ...); here it is 1.
    literal = []
    for yaw in (0.3, 1.2, 2.5):
        for x in (10.0, 37.3):
            b = box(x, 2.0, -1.0, 4.5, 1.9, 1.6, yaw)
            c_gt, c_pred = corners_dair(b)[0][list(PERM_DAIR)], corners_mmdet3d(b)[0][list(PERM_MMDET3D)]
            literal.append(box_iou(c_gt.tolist(), c_pred.tolist())[1])
            assert paired_iou_corners(c_gt[None], c_pred[None])[1][0] == pytest.approx(1.0, abs=1e-12)
    assert any(abs(v - 1.0) > 1e-3 for v in literal)
