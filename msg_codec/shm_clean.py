"""Remove the Fast DDS shared-memory files of dead processes (/dev/shm), as `fastdds shm clean` does.

Each Fast DDS segment or port file NAME in /dev/shm has a lock file NAME_el (or NAME_sl) that its owner holds
with flock while it is alive; a process killed with SIGKILL leaves the files behind (~70 MB per process
here). A lock file that can be locked here has no live owner: the segment, its lock files and, for a port,
the semaphore sem.NAME_mutex are removed. Live segments (other programs on the machine) are never touched.
`emiff demo` runs this at every start and says how much it freed.
"""
from __future__ import annotations

import fcntl
import os
import re
from pathlib import Path

SHM = Path("/dev/shm")
_LOCK = re.compile(r"^(fast(?:rtps|dds)_(?:port\d{1,5}|[0-9a-z]{16}))_(el|sl)$")


def _owner_alive(lock: Path) -> bool:
    try:
        with open(lock, "rb") as f:
            fcntl.flock(f, fcntl.LOCK_EX | fcntl.LOCK_NB)   # released when the file is closed
    except BlockingIOError:
        return True
    except OSError:
        return True        # not ours to judge (permissions): leave it
    return False


def clean_dead_segments(shm: Path = SHM) -> tuple[int, int]:
    """-> (files removed, bytes freed). Never raises for a file it cannot remove."""
    try:
        names = os.listdir(shm)
    except OSError:
        return 0, 0
    removed = freed = 0
    for name in names:
        m = _LOCK.match(name)
        if m is None or _owner_alive(shm / name):
            continue
        base = m.group(1)
        for victim in (base, f"{base}_el", f"{base}_sl", f"sem.{base}_mutex"):
            path = shm / victim
            try:
                size = path.stat().st_size
                path.unlink()
            except OSError:
                continue
            removed += 1
            freed += size
    return removed, freed
