"""Detections / ground truth as visualization_msgs/MarkerArray, both ways (docs/architecture.md#detections-as-markerarray).

Box layout (re-stated from emiff_core/geometry/boxes.py, which msg_codec must not import): a box is a row
(x, y, z, l, w, h, yaw) in `vehicle_lidar` (x forward, y left, z up), metres and radians; (x, y, z) is the
geometric centre (not the bottom), l runs along the heading, w across it, h is vertical, and yaw is the rotation
about +z, counter-clockwise from +x, 0 meaning the length lies along +x.

Encoding of one array:
  marker 0      DELETEALL (clears what the previous array drew)
  one per box   CUBE, ns = class, id = rank (0 = best), pose.position = centre, pose.orientation = yaw about z,
                scale = (l, w, h), text = repr(score) (exact round trip; viewers ignore text on a CUBE)
  optional      TEXT_VIEW_FACING in ns "labels", id = rank, above the box; display only, ignored when decoding
Decoded yaw is 2*atan2(qz, qw), wrapped to [-pi, pi).
"""
from __future__ import annotations

import math

import numpy as np
from geometry_msgs.msg import Point, Pose, Quaternion, Vector3
from std_msgs.msg import ColorRGBA
from visualization_msgs.msg import Marker, MarkerArray

from msg_codec.camera import ns_to_stamp, stamp_to_ns
from msg_codec.errors import InvalidValue, MarkerError

LABELS_NS = "labels"
# RGBA per class namespace; anything else gets DEFAULT_COLOR
COLORS = {"car": (0.10, 0.80, 0.20, 0.6)}
DEFAULT_COLOR = (1.0, 0.6, 0.0, 0.6)
LABEL_COLOR = (1.0, 1.0, 1.0, 1.0)
LABEL_HEIGHT_M = 0.8


def _check_boxes(boxes: np.ndarray, scores: np.ndarray) -> tuple[np.ndarray, np.ndarray]:
    boxes = np.asarray(boxes, dtype=np.float64)
    scores = np.asarray(scores, dtype=np.float64)
    if boxes.size == 0 and scores.size == 0:
        return boxes.reshape(0, 7), scores.reshape(0)
    if boxes.ndim != 2 or boxes.shape[1] != 7 or scores.shape != (boxes.shape[0],):
        raise InvalidValue(f"boxes {boxes.shape} / scores {scores.shape}: expected (N, 7) and (N,)")
    if not (np.isfinite(boxes).all() and np.isfinite(scores).all()):
        raise InvalidValue("boxes / scores: non-finite values")
    return boxes, scores


def _marker(stamp, frame_id: str, ns: str, idx: int, mtype: int, rgba) -> Marker:
    m = Marker()
    m.header.stamp = stamp
    m.header.frame_id = frame_id
    m.ns, m.id, m.type, m.action = ns, idx, mtype, Marker.ADD
    m.color = ColorRGBA(r=float(rgba[0]), g=float(rgba[1]), b=float(rgba[2]), a=float(rgba[3]))
    return m


def boxes_to_marker_array(boxes: np.ndarray, scores: np.ndarray, stamp_ns: int, frame_id: str = "vehicle_lidar",
                          ns: str = "car", labels: bool = False) -> MarkerArray:
    """boxes (N, 7), scores (N,) -> MarkerArray (DELETEALL, then N CUBEs in the given order = rank)."""
    boxes, scores = _check_boxes(boxes, scores)
    stamp = ns_to_stamp(stamp_ns)
    clear = Marker()
    clear.header.stamp, clear.header.frame_id, clear.action = stamp, frame_id, Marker.DELETEALL
    cubes, texts = [], []
    for i, (b, s) in enumerate(zip(boxes, scores)):
        x, y, z, l, w, h, yaw = (float(v) for v in b)
        m = _marker(stamp, frame_id, ns, i, Marker.CUBE, COLORS.get(ns, DEFAULT_COLOR))
        m.pose = Pose(position=Point(x=x, y=y, z=z),
                      orientation=Quaternion(x=0.0, y=0.0, z=math.sin(yaw / 2), w=math.cos(yaw / 2)))
        m.scale = Vector3(x=l, y=w, z=h)
        m.text = repr(float(s))
        cubes.append(m)
        if labels:
            t = _marker(stamp, frame_id, LABELS_NS, i, Marker.TEXT_VIEW_FACING, LABEL_COLOR)
            t.pose.position = Point(x=x, y=y, z=z + h / 2 + LABEL_HEIGHT_M)
            t.scale.z = LABEL_HEIGHT_M  # text height; x, y unused
            t.text = f"{ns} {float(s):.2f}"
            texts.append(t)
    return MarkerArray(markers=[clear, *cubes, *texts])


def _cube_row(i: int, m: Marker) -> tuple[list[float], float]:
    if m.type != Marker.CUBE or m.action != Marker.ADD:
        raise MarkerError(f"marker {i} (ns {m.ns!r} id {m.id}): type {m.type} action {m.action}, "
                          f"expected CUBE ({Marker.CUBE}) ADD ({Marker.ADD})")
    p, o, sc = m.pose.position, m.pose.orientation, m.scale
    vals = [p.x, p.y, p.z, sc.x, sc.y, sc.z, o.x, o.y, o.z, o.w]
    if not all(math.isfinite(v) for v in vals):
        raise MarkerError(f"marker {i} (ns {m.ns!r} id {m.id}): non-finite pose/scale {vals}")
    if abs(o.x) > 1e-6 or abs(o.y) > 1e-6 or (o.z == 0 and o.w == 0):
        raise MarkerError(f"marker {i} (ns {m.ns!r} id {m.id}): orientation {vals[6:]} is not a yaw about z")
    try:
        score = float(m.text)
    except ValueError:
        raise MarkerError(f"marker {i} (ns {m.ns!r} id {m.id}): text {m.text!r} is not a score") from None
    if not math.isfinite(score):
        raise MarkerError(f"marker {i} (ns {m.ns!r} id {m.id}): score {m.text!r} is not finite")
    yaw = math.remainder(2 * math.atan2(o.z, o.w), 2 * math.pi)       # (-pi, pi]
    if yaw >= math.pi:
        yaw -= 2 * math.pi
    return [p.x, p.y, p.z, sc.x, sc.y, sc.z, yaw], score


def marker_array_to_boxes(msg: MarkerArray) -> tuple[np.ndarray, np.ndarray, int]:
    """MarkerArray -> (boxes (N, 7) float64, scores (N,) float64, stamp_ns of the first marker), message order.

    DELETEALL markers and ns "labels" markers are skipped; any other non-CUBE marker is a MarkerError.
    """
    if not msg.markers:
        raise MarkerError("empty MarkerArray: expected a DELETEALL marker first (docs/architecture.md#topics-frames-and-stamps)")
    rows, scores = [], []
    for i, m in enumerate(msg.markers):
        if m.action == Marker.DELETEALL or m.ns == LABELS_NS:
            continue
        row, score = _cube_row(i, m)
        rows.append(row)
        scores.append(score)
    boxes = np.array(rows, dtype=np.float64).reshape(-1, 7)
    return boxes, np.array(scores, dtype=np.float64), stamp_to_ns(msg.markers[0].header.stamp)
