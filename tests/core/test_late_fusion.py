"""Late fusion (OpenDAIRV2X's rules): assignment, gate, score handling, transmitted bytes; hand-made frames."""
import itertools

import numpy as np

from emiff_core.geometry.boxes import corners_mmdet3d
from emiff_core.late_fusion import centre_and_size, hungarian, match, merge, transmitted_bytes


def _box(x, y, yaw=0.0):
    return [x, y, -1.0, 4.0, 1.8, 1.5, yaw]


def test_hungarian_is_the_optimal_assignment():
    rng = np.random.default_rng(0)
    for _ in range(100):
        r, c = (int(v) for v in rng.integers(1, 6, 2))
        a = rng.random((r, c))
        rows, cols = hungarian(a)
        n = min(r, c)
        brute = min(sum(a[i, j] for i, j in (zip(range(r), p) if r <= c else zip(p, range(c))))
                    for p in itertools.permutations(range(max(r, c)), n))
        assert len(rows) == n and np.isclose(a[rows, cols].sum(), brute)


def test_size_and_centre_from_corners():
    c, s = centre_and_size(corners_mmdet3d(np.array([_box(10.0, 2.0)])))
    np.testing.assert_allclose(c, [[10.0, 2.0, -1.0]], atol=1e-12)
    assert np.isclose(sorted(s[0][:2]), [1.8, 4.0]).all() and np.isclose(s[0][2], 1.5)


def test_hand_made_merge():
    veh = np.array([_box(10.0, 0.0), _box(30.0, 5.0)])
    veh_s = np.array([0.9, 0.6])
    inf = np.array([_box(30.4, 5.3),        # the same car as veh[1], 0.5 m away: matched, vehicle box kept
                    _box(10.5, 0.2),        # the same car as veh[0]
                    _box(60.0, -8.0),       # only the infra sees it: kept at 0.4 x its score
                    _box(33.5, 5.0)])       # near veh[1] but beyond the gate (3.5 m in x > size): kept
    inf_s = np.array([0.8, 0.7, 0.5, 0.3])
    ii, vv = match(corners_mmdet3d(inf), corners_mmdet3d(veh))
    assert sorted(zip(ii.tolist(), vv.tolist())) == [(0, 1), (1, 0)]
    boxes, scores = merge(veh, veh_s, inf, inf_s)
    np.testing.assert_allclose(boxes[:2], veh)                              # matched: the vehicle's boxes
    np.testing.assert_allclose(scores[:2], veh_s)                           # ... and the vehicle's scores
    np.testing.assert_allclose(boxes[2:], inf[[2, 3]])
    np.testing.assert_allclose(scores[2:], [0.2, 0.12])
    _, kept = merge(veh, veh_s, inf, inf_s, unmatched_infra_score=1.0)    # the roadside's own scores
    np.testing.assert_allclose(kept, [0.9, 0.6, 0.5, 0.3])


def test_one_to_one_and_empty_sides():
    veh = np.array([_box(10.0, 0.0)])
    inf = np.array([_box(10.2, 0.0), _box(10.3, 0.1)])                      # two infra boxes, one car
    boxes, scores = merge(veh, [0.9], inf, [0.8, 0.7])
    assert len(boxes) == 2 and np.allclose(scores, [0.9, 0.7 * 0.4])       # the nearer one matched
    b, s = merge(np.zeros((0, 7)), [], inf, [0.8, 0.7])
    np.testing.assert_allclose(s, [0.32, 0.28])
    b, s = merge(veh, [0.9], np.zeros((0, 7)), [])
    assert len(b) == 1 and s[0] == 0.9


def test_transmitted_bytes_as_the_toolkits_channel():
    assert transmitted_bytes(0) == 72 and transmitted_bytes(1) == 72 and transmitted_bytes(4) == 288


def test_move_boxes_follows_the_frames():
    from emiff_core.late_fusion import move_boxes
    rng = np.random.default_rng(4)
    boxes = np.concatenate([rng.normal(0, 20, (6, 3)), rng.uniform(1, 5, (6, 3)), rng.uniform(-3, 3, (6, 1))], 1)
    assert np.array_equal(move_boxes(boxes, np.eye(4)), boxes)         # the roadside used this very pose
    a = 0.3
    M = np.eye(4)
    M[:3, :3] = [[np.cos(a), -np.sin(a), 0], [np.sin(a), np.cos(a), 0], [0, 0, 1]]
    M[:3, 3] = [1.5, -2.0, 0.1]
    moved = move_boxes(boxes, M)
    # every corner moves with M: the moved box's corners are M applied to the old box's corners
    old = corners_mmdet3d(boxes).reshape(-1, 3)
    want = (old @ M[:3, :3].T + M[:3, 3]).reshape(-1, 8, 3)
    np.testing.assert_allclose(corners_mmdet3d(moved), want, atol=1e-9)
