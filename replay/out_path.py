"""Output paths of the commands that write files: created or refused with one line, before any work.

    out = check_output(a.out, inputs=[a.root], datasets=[a.root])

Refused: the output is one of the inputs (or the same file under another name), lies inside an input
dataset folder, or is an existing folder. A missing parent folder is created.
"""
from __future__ import annotations

import os
from pathlib import Path


class OutputPathError(ValueError):
    """An output path that cannot be used; the message says which and why."""


def check_output(out: str | os.PathLike, inputs=(), datasets=(), what: str = "output") -> Path:
    out_p = Path(out)
    real = out_p.resolve()
    for src in inputs:
        s = Path(src).resolve()
        if real == s or (out_p.exists() and s.exists() and os.path.samefile(out_p, s)):
            raise OutputPathError(f"{what} {out}: that is the input {src}; choose another path")
    for root in datasets:
        r = Path(root).resolve()
        if real.is_relative_to(r):
            raise OutputPathError(f"{what} {out}: inside the input dataset {root}; write outside it "
                                  f"(a dataset is read-only input)")
    if out_p.is_dir():
        raise OutputPathError(f"{what} {out}: is a folder; give a file path")
    try:
        real.parent.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputPathError(f"{what} {out}: cannot create its folder {real.parent} ({e.strerror or e})") from None
    return out_p


def check_output_dir(out: str | os.PathLike, datasets=(), what: str = "--out") -> Path:
    """A folder to write into: never inside (or equal to) an input dataset; created if missing."""
    out_p = Path(out)
    real = out_p.resolve()
    for root in datasets:
        r = Path(root).resolve()
        if real.is_relative_to(r):
            raise OutputPathError(f"{what} {out}: inside the input dataset {root}; write outside it")
    if out_p.exists() and not out_p.is_dir():
        raise OutputPathError(f"{what} {out}: exists and is not a folder")
    try:
        out_p.mkdir(parents=True, exist_ok=True)
    except OSError as e:
        raise OutputPathError(f"{what} {out}: cannot create it ({e.strerror or e})") from None
    return out_p
