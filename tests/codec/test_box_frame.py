"""Box frame (the late-fusion wire): an exact round trip, and one test per way untrusted bytes can be wrong."""
from __future__ import annotations

import struct
import zlib

import numpy as np
import pytest

from msg_codec import errors as E
from msg_codec.box_frame import (BOX_BYTES, BOXES_FORMAT, CRC_SIZE, HEADER_SIZE, MAX_BOXES, BoxFrame, decode_boxes,
                                 encode_boxes, is_box_format)
from msg_codec.feature_frame import FORMAT_PREFIX, msg_to_frame_bytes, frame_to_msg

OFF_VERSION, OFF_N, OFF_T = 4, 28, 32


def make(n=3, seed=0) -> BoxFrame:
    rng = np.random.default_rng(seed)
    boxes = np.concatenate([rng.normal(0, 30, (n, 3)), rng.uniform(1, 5, (n, 3)), rng.uniform(-3, 3, (n, 1))], 1)
    T = np.eye(4)
    T[:3, :3] = np.linalg.qr(rng.normal(size=(3, 3)))[0]
    T[:3, 3] = [2717.3, 1163.9, 19.8]                 # world translations are thousands of metres
    return BoxFrame(boxes, rng.uniform(0, 1, n), T, 1_626_155_123_456_789_000, 1_626_155_123_400_000_000, 7)


def resealed(data: bytes) -> bytes:
    """The bytes with a recomputed CRC (to reach the checks behind it)."""
    body = data[:-CRC_SIZE]
    return body + struct.pack("<I", zlib.crc32(body))


def test_round_trip_is_exact_and_sized():
    f = make(5)
    data = encode_boxes(f)
    assert len(data) == HEADER_SIZE + 5 * BOX_BYTES + CRC_SIZE == 160 + 320 + 4
    g = decode_boxes(data)
    assert np.array_equal(g.boxes, f.boxes) and np.array_equal(g.scores, f.scores)
    assert np.array_equal(g.T_world_vehicle_lidar, f.T_world_vehicle_lidar)
    assert (g.stamp_ns, g.pose_stamp_ns, g.seq) == (f.stamp_ns, f.pose_stamp_ns, f.seq)
    empty = decode_boxes(encode_boxes(make(0)))
    assert len(empty) == 0 and empty.boxes.shape == (0, 7)


def test_travels_on_the_feature_topic_format():
    assert BOXES_FORMAT.startswith(FORMAT_PREFIX) and is_box_format(BOXES_FORMAT)
    assert not is_box_format("emiff/v1;fp32")
    data = encode_boxes(make(2))
    assert msg_to_frame_bytes(frame_to_msg(data, 5, fmt=BOXES_FORMAT)) == data


@pytest.mark.parametrize("cut", [0, 10, HEADER_SIZE])
def test_short_frames(cut):
    with pytest.raises(E.FrameTooShort if cut < HEADER_SIZE + CRC_SIZE else E.LengthMismatch):
        decode_boxes(encode_boxes(make(2))[:cut])


def test_truncated_and_trailing():
    data = encode_boxes(make(2))
    with pytest.raises(E.TruncatedFrame, match="n = 2 boxes needs exactly"):
        decode_boxes(data[:-8])
    with pytest.raises(E.TrailingBytes):
        decode_boxes(data + b"\0" * 8)


def test_declared_count_checked_before_reading():
    data = bytearray(encode_boxes(make(1)))
    struct.pack_into("<I", data, OFF_N, MAX_BOXES + 1)
    with pytest.raises(E.LimitExceeded, match="at most"):
        decode_boxes(bytes(data))
    struct.pack_into("<I", data, OFF_N, 1_000)          # within the limit, but not the bytes present
    with pytest.raises(E.TruncatedFrame):
        decode_boxes(bytes(data))


def test_magic_version_and_checksum():
    data = encode_boxes(make(2))
    with pytest.raises(E.BadMagic):
        decode_boxes(b"EMFF" + data[4:])
    bad = bytearray(data)
    struct.pack_into("<H", bad, OFF_VERSION, 9)
    with pytest.raises(E.UnsupportedVersion):
        decode_boxes(bytes(bad))
    flipped = bytearray(data)
    flipped[HEADER_SIZE + 3] ^= 0x40
    with pytest.raises(E.ChecksumMismatch):
        decode_boxes(bytes(flipped))


@pytest.mark.parametrize("field,value,err", [
    ("box", np.nan, E.NonFiniteValue), ("size", -1.0, E.InvalidValue), ("score", 1.5, E.InvalidValue),
    ("pose_row", 0.5, E.InvalidValue), ("pose", np.inf, E.NonFiniteValue)])
def test_bad_values(field, value, err):
    f = make(2)
    data = bytearray(encode_boxes(f))
    off = {"box": HEADER_SIZE, "size": HEADER_SIZE + 8 * 3, "score": HEADER_SIZE + 8 * 7,
           "pose_row": OFF_T + 8 * 12, "pose": OFF_T + 8 * 3}[field]
    struct.pack_into("<d", data, off, value)
    with pytest.raises(err):
        decode_boxes(resealed(bytes(data)))


def test_encoder_refuses_mismatched_inputs():
    f = make(3)
    with pytest.raises(E.ShapeError):
        encode_boxes(BoxFrame(f.boxes, f.scores[:2], f.T_world_vehicle_lidar, 0, 0))
