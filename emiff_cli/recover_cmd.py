"""`emiff recover IN OUT`: the command line of replay/recover.py. An unusable output or a bad input: one line
on stderr and exit code 2."""
from __future__ import annotations

import argparse
import sys
from pathlib import Path

from replay.recover import recover


def main(argv: list[str] | None = None) -> int:
    p = argparse.ArgumentParser(prog="emiff recover", description="the messages of an unfinished MCAP (killed recorder) as a finalised one")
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
