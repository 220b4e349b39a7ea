"""TF for recordings: `/tf` and `/tf_static` as tf2_msgs/msg/TFMessage, written as CDR by hand (docs/nodes.md, "TF").

tf2_msgs is not on PyPI, so there is no rclpy class to serialise with: the message is one field,
`geometry_msgs/TransformStamped[] transforms`, and its CDR (little endian, classic CDR alignment: 4-byte
integers on 4, float64 on 8, counted from the first byte after the 4-byte encapsulation header) is written
here. The schema text comes from msg_codec.schema (its NOT_ON_PYPI table), so Foxglove and mcap_ros2 decode it.

What goes in (frames of the topic table: world, vehicle_lidar, vehicle_camera, infrastructure_camera):
- `/tf`, one message per vehicle pose: world -> vehicle_lidar at the pose's stamp;
- `/tf_static`, whenever a mounting is new or changed, all static transforms at once (as tf2's static
  broadcaster sends them): vehicle_lidar -> vehicle_camera (a vehicle camera pose composed with the
  vehicle pose of the same stamp) and world -> infrastructure_camera (the roadside camera is fixed in world;
  a replay of several sites changes it between scenes).
"""
from __future__ import annotations

import struct
from dataclasses import dataclass

import numpy as np

from msg_codec.camera import pose_to_T, rotation_to_quat, stamp_to_ns

TF_TYPE = "tf2_msgs/msg/TFMessage"
TF_TOPIC, TF_STATIC_TOPIC = "/tf", "/tf_static"
WORLD, VEHICLE_LIDAR, VEHICLE_CAMERA, INFRA_CAMERA = "world", "vehicle_lidar", "vehicle_camera", "infrastructure_camera"
SAME_TOL = 1e-9        # a mounting that moved less than this (m, rotation entries) is not re-sent


@dataclass(frozen=True)
class Transform:
    """T_parent<-child at a stamp (a point in `child` coordinates maps into `parent`)."""
    parent: str
    child: str
    stamp_ns: int
    T: np.ndarray          # (4, 4) float64, rigid


class _Cdr:
    """Little-endian classic CDR writer; offsets count from the first byte after the encapsulation."""

    def __init__(self):
        self.buf = bytearray()

    def _align(self, n: int) -> None:
        self.buf += b"\0" * (-len(self.buf) % n)

    def u32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<I", v)

    def i32(self, v: int) -> None:
        self._align(4)
        self.buf += struct.pack("<i", v)

    def f64(self, v: float) -> None:
        self._align(8)
        self.buf += struct.pack("<d", v)

    def string(self, s: str) -> None:
        data = s.encode("utf-8")
        self.u32(len(data) + 1)
        self.buf += data + b"\0"


def _transform_stamped(w: _Cdr, t: Transform) -> None:
    sec, nanosec = divmod(int(t.stamp_ns), 1_000_000_000)
    w.i32(sec)
    w.u32(nanosec)
    w.string(t.parent)
    w.string(t.child)
    for v in np.asarray(t.T, np.float64)[:3, 3]:
        w.f64(float(v))
    for v in rotation_to_quat(np.asarray(t.T, np.float64)[:3, :3]):   # x, y, z, w
        w.f64(float(v))


def tf_message_cdr(transforms: list[Transform]) -> bytes:
    """A tf2_msgs/msg/TFMessage as CDR bytes (encapsulation header 00 01 00 00: CDR little endian)."""
    w = _Cdr()
    w.u32(len(transforms))
    for t in transforms:
        _transform_stamped(w, t)
    return b"\x00\x01\x00\x00" + bytes(w.buf)


def transform_stamped_cdr(t: Transform) -> bytes:
    """One geometry_msgs/msg/TransformStamped as CDR (what rclpy can deserialise: the encoder's cross-check)."""
    w = _Cdr()
    _transform_stamped(w, t)
    return b"\x00\x01\x00\x00" + bytes(w.buf)


def _differs(a: np.ndarray | None, b: np.ndarray) -> bool:
    return a is None or not np.allclose(a, b, rtol=0.0, atol=SAME_TOL)


class TfFromPoses:
    """Turns the replay's pose messages into /tf and /tf_static messages, as a recording writes them.

        tf = TfFromPoses()
        for topic, stamp_ns, cdr in tf.add(topic_name, pose_msg): writer.write(topic, TF_TYPE, cdr, stamp_ns)

    Topics are recognised by how their name ends (so a namespace prefix is fine): `vehicle/pose`,
    `vehicle/camera/pose`, `infrastructure/camera/pose`. A vehicle camera pose waits (a few stamps) for
    the vehicle pose of its stamp."""

    def __init__(self, pending: int = 8):
        self._vehicle: dict[int, np.ndarray] = {}      # stamp -> T_world<-vehicle_lidar (the last few)
        self._camera: dict[int, np.ndarray] = {}       # stamp -> T_world<-vehicle_camera waiting for its vehicle pose
        self._static: dict[str, Transform] = {}        # child -> static transform
        self._keep = int(pending)
        self._changed = False                          # a static transform was added or moved since the last add()

    @staticmethod
    def kind(topic: str) -> str | None:
        for suffix, name in (("vehicle/camera/pose", "camera"), ("infrastructure/camera/pose", "infra"),
                             ("vehicle/pose", "vehicle")):
            if topic.endswith(suffix):
                return name
        return None

    def add(self, topic: str, msg) -> list[tuple[str, int, bytes]]:
        """One PoseStamped of `topic` -> the (topic, stamp_ns, TFMessage CDR) to write (maybe none)."""
        kind = self.kind(topic)
        if kind is None:
            return []
        stamp, T = stamp_to_ns(msg.header.stamp), pose_to_T(msg)
        out: list[tuple[str, int, bytes]] = []
        if kind == "vehicle":
            self._vehicle[stamp] = T
            self._trim(self._vehicle)
            out.append((TF_TOPIC, stamp, tf_message_cdr([Transform(WORLD, VEHICLE_LIDAR, stamp, T)])))
        elif kind == "camera":
            self._camera[stamp] = T
            self._trim(self._camera)
        else:
            self._set_static(Transform(WORLD, INFRA_CAMERA, stamp, T))
        for s in [s for s in self._camera if s in self._vehicle]:
            mount = np.linalg.inv(self._vehicle[s]) @ self._camera.pop(s)     # T_vehicle_lidar<-vehicle_camera
            self._set_static(Transform(VEHICLE_LIDAR, VEHICLE_CAMERA, s, mount))
        if self._changed:
            self._changed = False
            out.append((TF_STATIC_TOPIC, stamp, tf_message_cdr(list(self._static.values()))))
        return out

    def _set_static(self, t: Transform) -> None:
        old = self._static.get(t.child)
        if _differs(None if old is None else old.T, t.T):
            self._static[t.child] = t
            self._changed = True

    def _trim(self, d: dict) -> None:
        while len(d) > self._keep:
            del d[min(d)]
