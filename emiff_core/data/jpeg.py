"""Image size from a JPEG header (the SOF segment), without decoding the image.

The reader needs width/height for every frame of a 9k-pair split; decoding 18k full-HD JPEGs would take
minutes, walking the marker segments takes microseconds.
"""
from __future__ import annotations

import struct
from pathlib import Path

from emiff_core.data.errors import DatasetError

# start-of-frame markers (baseline, extended, progressive, lossless, ...): C0-CF minus DHT, JPG, DAC
_SOF = frozenset(range(0xC0, 0xD0)) - {0xC4, 0xC8, 0xCC}
_STANDALONE = frozenset(range(0xD0, 0xD8)) | {0x01}   # RSTn and TEM carry no length
_MAX_SEGMENTS = 10_000


def jpeg_size(path: Path, origin: str = "") -> tuple[int, int]:
    """(width, height) of a JPEG file; DatasetError if it is missing, not a regular file or not a JPEG."""
    from emiff_core.data.parse import check_regular
    check_regular(path, "(image)", origin, "JPEG file")   # a FIFO would block the read forever
    try:
        f = open(path, "rb")
    except FileNotFoundError:
        raise DatasetError(path, "(image)", "an existing JPEG file" + (f" (named by {origin})" if origin else ""),
                           "no such file") from None
    except OSError as exc:
        raise DatasetError(path, "(image)", "a readable JPEG file", exc.strerror or type(exc).__name__) from None
    with f:
        if f.read(2) != b"\xff\xd8":
            raise DatasetError(path, "(image)", "a JPEG (starting with FF D8)", "other bytes")
        for _ in range(_MAX_SEGMENTS):
            marker = _next_marker(f, path)
            if marker in _STANDALONE:
                continue
            if marker in (0xD9, 0xDA):   # end of image / start of scan before any frame header
                break
            head = f.read(2)
            if len(head) < 2:
                break
            (length,) = struct.unpack(">H", head)
            if marker in _SOF:
                body = f.read(5)   # precision (1), height (2), width (2)
                if len(body) < 5:
                    break
                _, height, width = struct.unpack(">BHH", body)
                if width == 0 or height == 0:
                    raise DatasetError(path, "(image)", "a JPEG frame header with a size", f"{width}x{height}")
                return int(width), int(height)
            if length < 2:
                break
            f.seek(length - 2, 1)
    raise DatasetError(path, "(image)", "a JPEG frame header (SOF marker)", "none before the image data")


def _next_marker(f, path: Path) -> int:
    """Read the next marker byte, skipping 0xFF fill bytes."""
    b = f.read(1)
    if b != b"\xff":
        raise DatasetError(path, "(image)", "a JPEG marker (FF xx)", "other bytes" if b else "end of file")
    while b == b"\xff":
        b = f.read(1)
    if not b:
        raise DatasetError(path, "(image)", "a JPEG marker (FF xx)", "end of file")
    return b[0]
