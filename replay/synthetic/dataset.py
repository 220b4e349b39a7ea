"""A synthetic DAIR-V2X-C-format folder, written atomically (`generate`; the command: emiff_cli/sample_cmd.py).

Writes a synthetic DAIR-V2X-C-format folder (layout.py); with --release-quirks the files take the forms
measured on the released files, a non-rigid infrastructure camera included (quirks.py, docs/dataset.md). The folder is built as OUT.partial and renamed
to OUT only when complete, so a failure or Ctrl-C leaves no half data set behind. Same seed and
options -> byte-identical JSON and JPEG files, whatever the worker count.
"""
from __future__ import annotations

import shutil
import sys
from pathlib import Path

from replay.synthetic.layout import make_plan, write_dataset

DEFAULT_SIZE = (960, 540)


def generate(out: Path, pairs: int, seed: int, size: tuple[int, int] = DEFAULT_SIZE, frames_per_scene: int = 15,
             workers: int = 1, progress=sys.stderr, release_quirks: bool = False) -> None:
    """Write the data set atomically: build OUT.partial, then rename it to OUT. Raises FileExistsError
    when OUT exists and is not empty; on any exception (Ctrl-C included) OUT.partial is removed."""
    out = Path(out)
    if out.exists() and (not out.is_dir() or any(out.iterdir())):
        raise FileExistsError(f"{out} exists and is not empty; choose a new folder or remove it")
    plan = make_plan(pairs, seed, size[0], size[1], frames_per_scene, release_quirks)
    partial = out.with_name(out.name + ".partial")
    if partial.exists():
        shutil.rmtree(partial)            # left by a killed run
    try:
        write_dataset(partial, plan, workers=max(1, workers), progress=progress)
        if out.exists():
            out.rmdir()
        partial.rename(out)
    except BaseException:
        shutil.rmtree(partial, ignore_errors=True)
        raise
