"""Rotated box IoU as the DAIR-V2X evaluator defines it (docs/evaluation.md#iou), vectorised with numpy.

Boxes are compared through their 8 corners in a *canonical* order: corners 0-3 the bottom face
counter-clockwise seen from above, 4-7 the top face (4 above 0, ...). The two corner orders of the project
(geometry/boxes.py) reach it through the official permutations:

    PERM_DAIR    = [3, 2, 1, 0, 7, 6, 5, 4]   perm_label, for DAIR `get_3d_8points` / `world_8_points` corners
    PERM_MMDET3D = [0, 4, 7, 3, 1, 5, 6, 2]   perm_pred, for mmdet3d corners (submission files)

  BEV:  I = area(bottom quad A ∩ bottom quad B);  A1, A2 = shoelace areas;  IoU_bev = I / (A1 + A2 - I)
  3D:   dz = max(0, min(a4.z, b4.z) - max(a0.z, b0.z))    (corners 0 and 4 only, so tilt is ignored)
        V = |c0-c1| * |c1-c2| * |c0-c4|;                    IoU_3d = I*dz / (V1 + V2 - I*dz)
  A zero denominator gives 0 (the official evaluator gets NaN there, which never passes `iou >= thr`).

Where this differs from the official code, and why:
  The official intersection is a Sutherland-Hodgman clip with a strict `>` inside test followed by
  ConvexHull(...).volume. When an edge of one box lies on an edge line of the other (an exact copy of a GT
  box, boxes sharing a side), its vertices are neither inside nor outside, the clip divides by a zero
  determinant, and the result is rounding-dependent: values outside [0, 1], or NaN -> exception -> IoU 0.
  Here the intersection polygon is built directly (vertices of each quad inside the other, with a 1e-9 m
  tolerance, plus every edge/edge crossing), ordered by angle about its centroid and measured with the
  shoelace formula: the TRUE intersection area, in [0, min(A1, A2)], for any configuration. For boxes in
  general position both give the same polygon (tested against the literal clip in tests/core/eval_reference.py).
  The official clip also needs the clip quad counter-clockwise (a clockwise one gives 0); here the inside
  test follows each quad's own winding.
"""
from __future__ import annotations

import numpy as np

from emiff_core.geometry.boxes import corners_mmdet3d

PERM_DAIR = (3, 2, 1, 0, 7, 6, 5, 4)     # docs/evaluation.md#iou perm_label
PERM_MMDET3D = (0, 4, 7, 3, 1, 5, 6, 2)  # docs/evaluation.md#iou perm_pred

_TOL_M = 1e-9        # inside / on-edge tolerance, metres (scaled up for large coordinates)
_CHUNK = 100_000     # pairs per vectorised step (24 candidate points each)


def _cross(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    return a[..., 0] * b[..., 1] - a[..., 1] * b[..., 0]


def shoelace_area(poly: np.ndarray) -> np.ndarray:
    """(..., V, 2) polygon vertices in order -> (...,) absolute area."""
    nxt = np.roll(poly, -1, axis=-2)
    return 0.5 * np.abs(_cross(poly, nxt).sum(axis=-1))


def _inside(pts: np.ndarray, quad: np.ndarray, tol: np.ndarray) -> np.ndarray:
    """(K, P, 2) points, (K, 4, 2) convex quads (either winding), (K,) tol -> (K, P) inside-or-on-boundary."""
    edge = np.roll(quad, -1, axis=1) - quad                               # (K, 4, 2)
    wind = np.sign(_cross(quad, np.roll(quad, -1, axis=1)).sum(axis=1))   # (K,) +1 CCW, -1 CW
    rel = pts[:, :, None, :] - quad[:, None, :, :]                        # (K, P, 4, 2)
    length = np.maximum(np.linalg.norm(edge, axis=-1), 1e-300)            # (K, 4)
    dist = _cross(edge[:, None], rel) / length[:, None] * wind[:, None, None]  # signed distance, >0 inside
    return (dist >= -tol[:, None, None]).all(axis=-1)


def _edge_crossings(a: np.ndarray, b: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(K, 4, 2) quads -> crossing points (K, 16, 2) of every edge of a with every edge of b, and validity."""
    a0, b0 = a[:, :, None, :], b[:, None, :, :]                           # (K, 4, 1, 2), (K, 1, 4, 2)
    da = (np.roll(a, -1, axis=1) - a)[:, :, None, :]
    db = (np.roll(b, -1, axis=1) - b)[:, None, :, :]
    denom = _cross(da, db)                                                # (K, 4, 4)
    scale = np.linalg.norm(da, axis=-1) * np.linalg.norm(db, axis=-1)
    ok = np.abs(denom) > 1e-12 * scale        # parallel edges: their overlap ends are vertices, found anyway
    safe = np.where(ok, denom, 1.0)
    w = b0 - a0
    t = _cross(w, db) / safe
    u = _cross(w, da) / safe
    eps = 1e-9
    ok &= (t >= -eps) & (t <= 1 + eps) & (u >= -eps) & (u <= 1 + eps)
    pts = a0 + t[..., None] * da                                          # (K, 4, 4, 2)
    return pts.reshape(len(a), 16, 2), ok.reshape(len(a), 16)


def _intersection_chunk(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    K = len(a)
    scale = np.maximum(1.0, np.maximum(np.abs(a).max(axis=(1, 2)), np.abs(b).max(axis=(1, 2))))
    tol = _TOL_M * scale                                                  # (K,)
    cross_pts, cross_ok = _edge_crossings(a, b)
    pts = np.concatenate([a, b, cross_pts], axis=1)                       # (K, 24, 2)
    ok = np.concatenate([_inside(a, b, tol), _inside(b, a, tol), cross_ok], axis=1)  # (K, 24)
    n = ok.sum(axis=1)
    centre = (pts * ok[..., None]).sum(axis=1) / np.maximum(n, 1)[:, None]  # (K, 2)
    rel = pts - centre[:, None, :]
    angle = np.where(ok, np.arctan2(rel[..., 1], rel[..., 0]), np.inf)
    order = np.argsort(angle, axis=1, kind="stable")
    rel = np.take_along_axis(rel, order[..., None], axis=1)
    ok = np.take_along_axis(ok, order, axis=1)
    # unused slots repeat the first vertex, so they add zero-length edges to the shoelace sum
    rel = np.where(ok[..., None], rel, rel[:, :1, :])
    area = shoelace_area(rel)
    return np.where(n >= 3, area, 0.0)


def quad_intersection_area(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """Pairwise: (K, 4, 2) and (K, 4, 2) convex quads -> (K,) true intersection area."""
    a = np.asarray(a, dtype=np.float64).reshape(-1, 4, 2)
    b = np.asarray(b, dtype=np.float64).reshape(-1, 4, 2)
    if len(a) != len(b):
        raise ValueError(f"quad_intersection_area: {len(a)} quads vs {len(b)} quads; expected pairs")
    out = np.zeros(len(a))
    for s in range(0, len(a), _CHUNK):
        out[s:s + _CHUNK] = _intersection_chunk(a[s:s + _CHUNK], b[s:s + _CHUNK])
    return out


def paired_iou_corners(c1: np.ndarray, c2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """Pairwise: (K, 8, 3) and (K, 8, 3) canonical-order corners -> (iou_3d (K,), iou_bev (K,))."""
    c1 = np.asarray(c1, dtype=np.float64).reshape(-1, 8, 3)
    c2 = np.asarray(c2, dtype=np.float64).reshape(-1, 8, 3)
    inter = quad_intersection_area(c1[:, :4, :2], c2[:, :4, :2])           # (K,)
    a1, a2 = shoelace_area(c1[:, :4, :2]), shoelace_area(c2[:, :4, :2])
    union = a1 + a2 - inter
    iou_bev = np.divide(inter, union, out=np.zeros_like(inter), where=union > 0)
    dz = np.maximum(0.0, np.minimum(c1[:, 4, 2], c2[:, 4, 2]) - np.maximum(c1[:, 0, 2], c2[:, 0, 2]))
    inter3 = inter * dz
    union3 = _volume(c1) + _volume(c2) - inter3
    iou_3d = np.divide(inter3, union3, out=np.zeros_like(inter3), where=union3 > 0)
    return iou_3d, iou_bev


def _volume(c: np.ndarray) -> np.ndarray:
    """(K, 8, 3) canonical corners -> |c0-c1|·|c1-c2|·|c0-c4| (docs/evaluation.md#iou box3d_vol)."""
    n = np.linalg.norm
    return n(c[:, 0] - c[:, 1], axis=-1) * n(c[:, 1] - c[:, 2], axis=-1) * n(c[:, 0] - c[:, 4], axis=-1)


def candidate_pairs(q1: np.ndarray, q2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """(N, 4, 2), (M, 4, 2) quads -> index arrays (i, j) of the pairs whose circumscribed circles meet.

    Every other pair has zero intersection, so the polygon work is done only where it can matter.
    """
    cen1, cen2 = q1.mean(axis=1), q2.mean(axis=1)                         # (N, 2), (M, 2)
    r1 = np.linalg.norm(q1 - cen1[:, None], axis=-1).max(axis=1)
    r2 = np.linalg.norm(q2 - cen2[:, None], axis=-1).max(axis=1)
    d = np.linalg.norm(cen1[:, None, :] - cen2[None, :, :], axis=-1)      # (N, M)
    return np.nonzero(d <= r1[:, None] + r2[None, :] + 1e-6)


def iou_corners(c1: np.ndarray, c2: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    """All pairs: (N, 8, 3) and (M, 8, 3) canonical-order corners -> (iou_3d (N, M), iou_bev (N, M))."""
    c1 = np.asarray(c1, dtype=np.float64).reshape(-1, 8, 3)
    c2 = np.asarray(c2, dtype=np.float64).reshape(-1, 8, 3)
    out3, outb = np.zeros((len(c1), len(c2))), np.zeros((len(c1), len(c2)))
    if len(c1) and len(c2):
        i, j = candidate_pairs(c1[:, :4, :2], c2[:, :4, :2])
        out3[i, j], outb[i, j] = paired_iou_corners(c1[i], c2[j])
    return out3, outb


def canonical_from_boxes(boxes: np.ndarray) -> np.ndarray:
    """(N, 7) boxes (geometry/boxes.py layout) -> (N, 8, 3) canonical-order corners."""
    return corners_mmdet3d(boxes)[:, list(PERM_MMDET3D)]


def bev_iou(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) and (M, 7) boxes -> (N, M) rotated BEV IoU (for rotated NMS and for the evaluator)."""
    return iou_corners(canonical_from_boxes(a), canonical_from_boxes(b))[1]


def iou_3d(a: np.ndarray, b: np.ndarray) -> np.ndarray:
    """(N, 7) and (M, 7) boxes -> (N, M) 3D IoU (BEV polygon overlap times vertical overlap)."""
    return iou_corners(canonical_from_boxes(a), canonical_from_boxes(b))[0]
