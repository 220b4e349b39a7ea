"""`emiff recover IN OUT`: the messages of an MCAP without summary (a recorder killed with kill -9, power
loss: IN is usually OUT.partial) as a finalised MCAP; says how many messages were recovered.

Every chunk is checked (size, CRC) before its messages are copied (replay/mcap_read.py); the copy stops at
the first incomplete or corrupt record. A finalised IN is copied whole if every record checks (exit 0), or
refused with the defect named (exit 2).
"""
from __future__ import annotations

import argparse
import sys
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


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="emiff recover", description=__doc__.split("\n")[0])
    p.add_argument("input", type=Path, help="MCAP to read (e.g. OUT.mcap.partial of a killed recorder)")
    p.add_argument("output", type=Path, help="finalised MCAP to write (never the input)")
    a = p.parse_args(argv)
    from replay.mcap_io import McapIOError
    from replay.out_path import OutputPathError, check_output
    try:
        check_output(a.output, inputs=[a.input])
    except OutputPathError as e:
        print(f"emiff recover: {e}", file=sys.stderr)
        return 2
    try:
        n, note = recover(a.input, a.output)
    except (McapIOError, OSError) as e:
        print(f"emiff recover: {e}", file=sys.stderr)
        return 2
    print(f"emiff recover: {note}" if note else f"emiff recover: {a.input} was finalised; every record checked",
          file=sys.stderr)
    print(f"recover summary: messages={n} file={a.output}")
    return 0


if __name__ == "__main__":
    sys.exit(main())
