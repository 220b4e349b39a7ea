"""Rotated BEV NMS (docs/model.md#3d-neck-head-and-losses test_cfg) against a brute-force loop with a reference IoU
written here (Sutherland-Hodgman clip of two convex quads, shoelace area)."""
from __future__ import annotations

import numpy as np
import pytest

from emiff_core.geometry.iou import bev_iou
from emiff_core.model.nms import rotated_nms


def bev_quad(box) -> np.ndarray:
    """(7,) box -> (4, 2) BEV corners, counter-clockwise."""
    x, y, _, l, w, _, yaw = box
    local = np.array([[l, w], [-l, w], [-l, -w], [l, -w]]) / 2
    c, s = np.cos(yaw), np.sin(yaw)
    return local @ np.array([[c, s], [-s, c]]) + [x, y]


def area(poly) -> float:
    if len(poly) < 3:
        return 0.0
    p = np.asarray(poly)
    return 0.5 * abs(np.sum(p[:, 0] * np.roll(p[:, 1], -1) - np.roll(p[:, 0], -1) * p[:, 1]))


def clip(subject, clipper):
    """Sutherland-Hodgman: the part of convex `subject` inside convex counter-clockwise `clipper`."""
    out = list(subject)
    for i in range(len(clipper)):
        a, b = clipper[i], clipper[(i + 1) % len(clipper)]
        side = lambda p: (b[0] - a[0]) * (p[1] - a[1]) - (b[1] - a[1]) * (p[0] - a[0])  # noqa: E731
        inp, out = out, []
        for j in range(len(inp)):
            p, q = inp[j], inp[(j + 1) % len(inp)]
            sp, sq = side(p), side(q)
            if sp >= 0:
                out.append(p)
            if sp * sq < 0:
                out.append(p + (q - p) * (sp / (sp - sq)))
        if not out:
            break
    return out


def ref_iou(a, b) -> float:
    qa, qb = bev_quad(a), bev_quad(b)
    inter = area(clip(qa, qb))
    return inter / (area(qa) + area(qb) - inter)


def brute_force_nms(boxes, scores, thr) -> list[int]:
    remaining = sorted(range(len(boxes)), key=lambda i: -scores[i])
    keep = []
    while remaining:
        best = remaining.pop(0)
        keep.append(best)
        remaining = [j for j in remaining if ref_iou(boxes[best], boxes[j]) <= thr]
    return keep


def random_boxes(rng, n: int) -> np.ndarray:
    """Cars clustered in a small area so that many overlap; half are jittered copies (high IoU)."""
    m = n - n // 2
    base = np.column_stack([rng.uniform(0, 12, m), rng.uniform(-6, 6, m), rng.uniform(-2, 0, m),
                            rng.uniform(3, 5, m), rng.uniform(1.5, 2.2, m), rng.uniform(1.4, 1.8, m),
                            rng.uniform(-np.pi, np.pi, m)])
    copies = base[rng.integers(0, m, n // 2)] + rng.normal(0, [0.3, 0.3, 0.1, 0.1, 0.1, 0.1, 0.1], (n // 2, 7))
    return np.vstack([base, copies])


def test_reference_iou_on_hand_cases():
    a = np.array([0, 0, 0, 4, 2, 1.5, 0.0])
    assert ref_iou(a, a) == pytest.approx(1.0)
    assert ref_iou(a, a + [2, 0, 0, 0, 0, 0, 0]) == pytest.approx(1 / 3)   # half overlap: 4 / (8 + 8 - 4)
    assert ref_iou(a, a + [0, 0, 0, 0, 0, 0, np.pi]) == pytest.approx(1.0)
    sq = np.array([0, 0, 0, 2, 2, 1, 0.0])
    octagon = 8 * (np.sqrt(2) - 1)                 # a 2x2 square with itself turned 45°: inradius-1 octagon
    assert ref_iou(sq, sq + [0, 0, 0, 0, 0, 0, np.pi / 4]) == pytest.approx(octagon / (8 - octagon))
    assert ref_iou(a, a + [10, 0, 0, 0, 0, 0, 0]) == 0.0


def test_geometry_bev_iou_agrees_with_reference():
    rng = np.random.default_rng(0)
    boxes = random_boxes(rng, 25)
    got = bev_iou(boxes, boxes)
    want = np.array([[ref_iou(a, b) for b in boxes] for a in boxes])
    np.testing.assert_allclose(got, want, atol=1e-9)


@pytest.mark.parametrize("thr", [0.01, 0.1, 0.3, 0.6])
@pytest.mark.parametrize("seed", [1, 2, 3])
def test_rotated_nms_matches_brute_force(seed, thr):
    rng = np.random.default_rng(seed)
    boxes = random_boxes(rng, 40)
    scores = rng.uniform(0, 1, 40)
    keep = rotated_nms(boxes, scores, thr)
    want = brute_force_nms(boxes, scores, thr)
    assert keep.tolist() == want
    assert 1 < len(keep) < 40                      # something was suppressed, not everything
    # with the reference IoU passed in, the same
    assert rotated_nms(boxes, scores, thr, iou_fn=lambda a, b: np.array([[ref_iou(p, q) for q in b] for p in a])).tolist() == want


def test_rotated_nms_edge_cases():
    assert rotated_nms(np.zeros((0, 7)), np.zeros(0), 0.1).shape == (0,)
    one = np.array([[1, 2, 0, 4, 2, 1.5, 0.3]])
    assert rotated_nms(one, np.array([0.5]), 0.1).tolist() == [0]
    # a copy rotated by π is the same footprint: suppressed; a far box is kept
    boxes = np.vstack([one, one + [0, 0, 0, 0, 0, 0, np.pi], one + [20, 0, 0, 0, 0, 0, 0]])
    assert rotated_nms(boxes, np.array([0.2, 0.9, 0.5]), 0.5).tolist() == [1, 2]
    with pytest.raises(ValueError, match="3 boxes but 2 scores"):
        rotated_nms(boxes, np.array([0.2, 0.9]), 0.5)


def test_default_nms_equals_the_full_iou_matrix_path():
    """upper_bev_iou (pairs i < j only) gives the same kept boxes as the full bev_iou matrix, and the same
    IoU values on the pairs it fills."""
    from emiff_core.geometry.iou import bev_iou
    from emiff_core.model.nms import rotated_nms, upper_bev_iou
    rng = np.random.default_rng(5)
    n = 100
    centres = rng.uniform([0, -20], [60, 20], (n // 5, 2)).repeat(5, 0) + rng.normal(0, 0.6, (n, 2))
    boxes = np.c_[centres, np.full(n, -1.0), rng.uniform(3.5, 4.5, n), rng.uniform(1.6, 2.0, n),
                  np.full(n, 1.5), rng.uniform(-3, 3, n)]
    scores = rng.uniform(0, 1, n)
    full, up = bev_iou(boxes, boxes), upper_bev_iou(boxes)
    iu = np.triu_indices(n, 1)
    assert np.array_equal(up[iu], full[iu]) and (up[iu] > 0).sum() > n
    assert not up[np.tril_indices(n)].any()
    for thr in (0.01, 0.1, 0.5):
        want = rotated_nms(boxes, scores, thr, iou_fn=bev_iou)
        assert np.array_equal(rotated_nms(boxes, scores, thr), want)
        assert 0 < len(want) < n
