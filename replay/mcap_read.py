"""Reading an MCAP record by record, with every checksum checked, and recovery of files without a summary.

Every reader of the project goes through `walk` (replay/mcap_io.py: read_summary, iter_raw, read_metadata):
  - each record's declared length must fit in the file (no allocation beyond it);
  - a chunk's size, compression and uncompressed CRC are checked before any of its messages is given out, so
    nothing is published or scored from a chunk that failed;
  - the data section CRC (DataEnd) is checked when the file has one.
A file that ends with the MCAP magic is *finalised*: any defect is a McapCorrupt naming the record, its
offset and what was expected. A file that does not (a recorder killed with kill -9, power loss, a `.partial`)
is *unfinished*: its complete records are recovered and `Walk.note` says how many messages that was and where
the data stops. `emiff recover IN OUT` writes them to a finalised file (replay/recover.py).
"""
from __future__ import annotations

import io
import os
import struct
import zlib
from dataclasses import dataclass, field
from pathlib import Path
from typing import Iterator

from mcap.exceptions import McapError
from mcap.opcode import Opcode
from mcap.records import Channel, Chunk, DataEnd, Message, Metadata, Schema
from mcap.data_stream import ReadDataStream

MAGIC = b"\x89MCAP0\r\n"
MAX_CHUNK_BYTES = 1 << 30          # uncompressed size a chunk may declare (the writer's chunks are 4 MiB)
_HEAD = struct.Struct("<BQ")       # opcode, record length
_NAMES = {int(o): o.name for o in Opcode}


class McapCorrupt(ValueError):
    """A record that failed its checks: the message names the file, the record, the offset and the expectation."""


@dataclass
class Walk:
    """What a walk found; filled as it goes, final when the generator is exhausted."""
    path: Path
    finalised: bool = False
    messages: int = 0
    end_offset: int = 0              # where the last complete record ends
    note: str | None = None          # unfinished file: what was recovered and why reading stopped
    schemas: dict[int, Schema] = field(default_factory=dict)
    channels: dict[int, Channel] = field(default_factory=dict)


def _fail(walk: Walk, what: str, offset: int, opcode: int | None, reason: str) -> None:
    """Finalised file: raise. Unfinished: record where the recoverable data stops (the walk then ends)."""
    name = _NAMES.get(opcode, f"opcode 0x{opcode:02x}") if opcode is not None else "record"
    text = f"{walk.path}: {what} {name} record at offset {offset}: {reason}"
    if walk.finalised:
        raise McapCorrupt(text)
    walk.note = (f"{walk.path}: no summary (not finalised: recorder killed?); recovered {walk.messages} messages "
                 f"from the first {walk.end_offset} B; the data stops at offset {offset} ({name}: {reason})")


def _chunk_records(chunk: Chunk) -> list:
    """The records inside a chunk after its size and CRC checks (McapCorrupt with the reason otherwise)."""
    import zstandard
    if chunk.uncompressed_size > MAX_CHUNK_BYTES:
        raise McapCorrupt(f"declares {chunk.uncompressed_size} B uncompressed, expected at most {MAX_CHUNK_BYTES}")
    if chunk.compression == "zstd":
        try:
            data = zstandard.ZstdDecompressor().decompress(chunk.data, max_output_size=chunk.uncompressed_size)
        except zstandard.ZstdError as e:
            raise McapCorrupt(f"zstd data does not decompress ({e})") from None
    elif chunk.compression == "":
        data = chunk.data
    else:
        raise McapCorrupt(f"compression {chunk.compression!r}, expected 'zstd' or none")
    if len(data) != chunk.uncompressed_size:
        raise McapCorrupt(f"decompresses to {len(data)} B, the chunk declares {chunk.uncompressed_size} B")
    if chunk.uncompressed_crc != 0 and zlib.crc32(data) != chunk.uncompressed_crc:
        raise McapCorrupt(f"CRC32 of the content is 0x{zlib.crc32(data):08x}, the chunk declares "
                          f"0x{chunk.uncompressed_crc:08x}")
    out, pos = [], 0
    while pos < len(data):
        if pos + _HEAD.size > len(data):
            raise McapCorrupt(f"inner record at {pos} is cut short")
        op, n = _HEAD.unpack_from(data, pos)
        if n > len(data) - pos - _HEAD.size:
            raise McapCorrupt(f"inner record at {pos} declares {n} B, {len(data) - pos - _HEAD.size} B left")
        body = data[pos + _HEAD.size:pos + _HEAD.size + n]
        out.append(_parse(op, body))
        pos += _HEAD.size + n
    return out


def _parse(op: int, body: bytes):
    """One record body -> its mcap.records object (Schema, Channel, Message, Metadata, Chunk, DataEnd) or None."""
    stream = ReadDataStream(io.BytesIO(body))
    try:
        if op == Opcode.MESSAGE:
            return Message.read(stream, len(body))
        for code, cls in ((Opcode.SCHEMA, Schema), (Opcode.CHANNEL, Channel), (Opcode.METADATA, Metadata),
                          (Opcode.CHUNK, Chunk), (Opcode.DATA_END, DataEnd)):
            if op == code:
                rec = cls.read(stream)
                if stream.count != len(body) and op != Opcode.CHUNK:
                    raise McapCorrupt(f"{len(body)} B record, its fields take {stream.count} B")
                return rec
    except (struct.error, UnicodeDecodeError, McapError, EOFError, ValueError) as e:
        if isinstance(e, McapCorrupt):
            raise
        raise McapCorrupt(f"fields do not parse ({type(e).__name__}: {e})") from None
    return None                      # index and summary records: not needed to read the messages


def walk(path: str | os.PathLike, w: Walk | None = None, chunks: bool = True) -> Iterator[tuple]:
    """Yield ('message', schema, channel, Message) and ('metadata', Metadata) in file order. `chunks` False:
    metadata only (chunks are skipped unread). Raises McapCorrupt (finalised file) or McapCorrupt/OSError on
    an unreadable start; an unfinished file ends early with `w.note` set."""
    path = Path(path)
    w = w if w is not None else Walk(path)
    if not path.is_file():
        raise McapCorrupt(f"{path}: no such MCAP file (expected a regular file)")
    size = path.stat().st_size
    with open(path, "rb") as f:
        head = f.read(len(MAGIC))
        if head != MAGIC:
            raise McapCorrupt(f"{path}: offset 0: expected the MCAP magic {MAGIC!r}, got {head[:8]!r} "
                              f"({size} B file)")
        if size >= 2 * len(MAGIC):
            f.seek(size - len(MAGIC))
            w.finalised = f.read(len(MAGIC)) == MAGIC
            f.seek(len(MAGIC))
        crc, offset = zlib.crc32(MAGIC), len(MAGIC)
        w.end_offset = offset
        while True:
            raw = f.read(_HEAD.size)
            if len(raw) < _HEAD.size:
                why = "the file ends there" if not raw else f"the file ends {len(raw)} B into a record header"
                return _fail(w, "missing", offset, None, f"expected a DataEnd record and a summary; {why}")
            op, n = _HEAD.unpack(raw)
            left = size - offset - _HEAD.size
            if n > left:
                return _fail(w, "truncated", offset, op, f"declares {n} B, only {left} B left in the file")
            if op == Opcode.CHUNK and not chunks:
                f.seek(n, os.SEEK_CUR)
                body = b""
            else:
                body = f.read(n)
            try:
                rec = _parse(op, body) if body or op != Opcode.CHUNK else None
                if op == Opcode.DATA_END and chunks and rec.data_section_crc not in (0, crc):
                    raise McapCorrupt(f"data section CRC32 is 0x{crc:08x}, DataEnd declares "
                                      f"0x{rec.data_section_crc:08x}")
                inner = _chunk_records(rec) if isinstance(rec, Chunk) else [rec]
            except McapCorrupt as e:
                return _fail(w, "corrupt", offset, op, str(e))
            crc = zlib.crc32(body, zlib.crc32(raw, crc)) if body or op != Opcode.CHUNK else crc
            offset += _HEAD.size + n
            for r in inner:
                yield from _emit(w, r, offset)
            w.end_offset = offset
            if op in (Opcode.DATA_END, Opcode.FOOTER):
                return None          # the summary section follows: the walk has what it needs


def _emit(w: Walk, r, offset: int) -> Iterator[tuple]:
    if isinstance(r, Schema):
        w.schemas[r.id] = r
    elif isinstance(r, Channel):
        w.channels[r.id] = r
    elif isinstance(r, Metadata):
        yield ("metadata", r)
    elif isinstance(r, Message):
        ch = w.channels.get(r.channel_id)
        if ch is None:
            raise McapCorrupt(f"{w.path}: message before offset {offset} is on channel {r.channel_id}, "
                              f"which no Channel record defines")
        w.messages += 1
        yield ("message", w.schemas.get(ch.schema_id), ch, r)
