"""The messages of an MCAP without summary (a recorder killed with kill -9, power loss: IN is usually
OUT.partial) as a finalised MCAP (`emiff recover IN OUT`, emiff_cli/recover_cmd.py); returns how many.

Every chunk is checked (size, CRC) before its messages are copied (replay/mcap_read.py); the copy stops at
the first incomplete or corrupt record. A finalised IN is copied whole if every record checks (exit 0), or
refused with the defect named (exit 2).
"""
from __future__ import annotations

from pathlib import Path


def recover(src: Path, out: Path) -> tuple[int, str | None]:
    """-> (messages written, the recovery note; None for a finalised input). McapIOError on a bad input."""
    from replay.mcap_io import McapIOError, McapWriter, _walk
    from replay.mcap_read import Walk
    if out.resolve() == src.resolve():
        raise McapIOError(f"{out}: the output is the input; choose another OUT")
    w = Walk(src)
    with McapWriter(out, library="emiff recover") as writer:
        for kind, *rest in _walk(src, w):
            if kind == "metadata":
                writer.add_metadata(rest[0].name, dict(rest[0].metadata))
                continue
            schema, channel, m = rest
            if schema is None:
                raise McapIOError(f"{src}: channel {channel.topic} has no schema; expected a ros2msg schema")
            writer.write(channel.topic, schema.name, m.data, m.log_time, m.publish_time, m.sequence)
    if w.messages == 0:
        out.unlink(missing_ok=True)
        raise McapIOError(f"{src}: no complete message in its first {w.end_offset} B; nothing to recover")
    return w.messages, w.note
