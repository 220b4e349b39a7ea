"""The late-fusion wire (`wire:=boxes`): the infrastructure's own detections as one binary frame.

Late fusion sends boxes instead of a feature. The roadside detector places its voxel grid in the vehicle's
frame through the vehicle pose it received (V2X vehicles broadcast their position), so its boxes are in
`vehicle_lidar` at that pose; the frame carries the pose with them, and the vehicle moves the boxes into
its own frame at its own stamp (docs/experiments.md#late-fusion). It travels on the feature topic in a
CompressedImage whose `format` is BOXES_FORMAT.

Layout (little endian), 4 + 2 + 2 + 8 + 8 + 4 + 4 + 128 = 160 B of header, then n boxes, then a CRC32 of
everything before it:
    magic "EMBX", version u16, reserved u16 (0), stamp_ns i64 (infrastructure image), pose_stamp_ns i64
    (the vehicle pose used), seq u32, n u32, T_world<-vehicle_lidar of that pose (16 float64, row major),
    n x (x, y, z, l, w, h, yaw, score) float64 (64 B per box: exactly the detector's numbers), crc32 u32.
Decoding untrusted bytes checks the length against n before reading, every number finite, sizes > 0,
scores in [0, 1] and a rigid-looking pose (last row 0 0 0 1); each failure is one CodecError line.
"""
from __future__ import annotations

import struct
import zlib
from dataclasses import dataclass

import numpy as np

from msg_codec import errors as E
from msg_codec.feature_frame import FORMAT_PREFIX

MAGIC = b"EMBX"
VERSION = 1
BOXES_FORMAT = f"{FORMAT_PREFIX}_boxes/v{VERSION}"   # starts with "emiff", as every feature-topic format
_HEADER = struct.Struct("<4sHHqqII16d")
HEADER_SIZE = _HEADER.size                       # 160
BOX_NUMBERS = 8                                  # x, y, z, l, w, h, yaw, score
BOX_BYTES = 8 * BOX_NUMBERS                      # 64
CRC_SIZE = 4
MAX_BOXES = 4096                                 # a frame's NMS keeps at most a few hundred


@dataclass
class BoxFrame:
    """boxes (N, 7) float64 in vehicle_lidar at the pose T_world_vehicle_lidar (x, y, z, l, w, h, yaw;
    centre z), scores (N,) float64; stamp_ns of the infrastructure image, pose_stamp_ns of the pose."""
    boxes: np.ndarray
    scores: np.ndarray
    T_world_vehicle_lidar: np.ndarray
    stamp_ns: int
    pose_stamp_ns: int
    seq: int = 0

    def __len__(self) -> int:
        return len(self.boxes)


def is_box_format(fmt: str) -> bool:
    return fmt.startswith(f"{FORMAT_PREFIX}_boxes/")


def encode_boxes(f: BoxFrame) -> bytes:
    boxes = np.asarray(f.boxes, np.float64).reshape(-1, 7)
    scores = np.asarray(f.scores, np.float64).reshape(-1)
    T = np.asarray(f.T_world_vehicle_lidar, np.float64)
    if len(boxes) != len(scores) or T.shape != (4, 4) or len(boxes) > MAX_BOXES:
        raise E.ShapeError(f"box frame: {len(boxes)} boxes, {len(scores)} scores, pose {T.shape}: expected as "
                           f"many scores as boxes (at most {MAX_BOXES}) and a (4, 4) pose")
    head = _HEADER.pack(MAGIC, VERSION, 0, int(f.stamp_ns), int(f.pose_stamp_ns), int(f.seq) % 2**32,
                        len(boxes), *T.ravel())
    body = head + np.concatenate([boxes, scores[:, None]], axis=1).astype("<f8").tobytes()
    return body + struct.pack("<I", zlib.crc32(body))


def decode_boxes(data: bytes | bytearray | memoryview) -> BoxFrame:
    """Box frame bytes (untrusted) -> BoxFrame. Raises a CodecError subclass naming the field."""
    mv = memoryview(data).cast("B")
    if len(mv) < HEADER_SIZE + CRC_SIZE:
        raise E.FrameTooShort(f"box frame: {len(mv)} B, a header and checksum need {HEADER_SIZE + CRC_SIZE} B")
    magic, version, _reserved, stamp, pose_stamp, seq, n, *T = _HEADER.unpack_from(mv, 0)
    if magic != MAGIC:
        raise E.BadMagic(f"box frame: magic {bytes(magic)!r}, expected {MAGIC!r}")
    if version != VERSION:
        raise E.UnsupportedVersion(f"box frame: version {version}, this decoder reads {VERSION}")
    if n > MAX_BOXES:
        raise E.LimitExceeded(f"box frame: n {n} boxes, at most {MAX_BOXES}")
    want = HEADER_SIZE + BOX_BYTES * n + CRC_SIZE
    if len(mv) != want:
        cls = E.TruncatedFrame if len(mv) < want else E.TrailingBytes
        raise cls(f"box frame: {len(mv)} B, n = {n} boxes needs exactly {want} B")
    (crc,) = struct.unpack_from("<I", mv, want - CRC_SIZE)
    if zlib.crc32(mv[:want - CRC_SIZE]) != crc:
        raise E.ChecksumMismatch("box frame: CRC32 does not match the bytes (corrupted on the way)")
    T = np.array(T, np.float64).reshape(4, 4)
    rows = np.frombuffer(mv[HEADER_SIZE:want - CRC_SIZE], dtype="<f8").reshape(n, BOX_NUMBERS).astype(np.float64)
    for name, a in (("T_world_vehicle_lidar", T), ("boxes", rows)):
        if not np.isfinite(a).all():
            raise E.NonFiniteValue(f"box frame: {name} has non-finite values")
    if not np.array_equal(T[3], [0.0, 0.0, 0.0, 1.0]):
        raise E.InvalidValue(f"box frame: T_world_vehicle_lidar last row {T[3].tolist()}, expected [0, 0, 0, 1]")
    if (rows[:, 3:6] <= 0).any():
        raise E.InvalidValue("box frame: a box with size l, w or h <= 0")
    if ((rows[:, 7] < 0) | (rows[:, 7] > 1)).any():
        raise E.InvalidValue("box frame: a score outside [0, 1]")
    return BoxFrame(rows[:, :7].copy(), rows[:, 7].copy(), T, stamp, pose_stamp, seq)
