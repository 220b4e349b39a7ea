"""A tiny progress bar on stderr (no dependency). On a terminal it redraws one line; otherwise (logs, tests)
it prints a plain line at each tenth so that captured output stays short."""
from __future__ import annotations

import sys
import time
from typing import TextIO


class Progress:
    """`with Progress(total, "convert") as bar: ... bar.update()`."""

    def __init__(self, total: int, label: str, stream: TextIO | None = None, min_interval_s: float = 0.2):
        self.total = max(int(total), 0)
        self.label = label
        self.done = 0
        self._stream = stream if stream is not None else sys.stderr
        self._tty = bool(getattr(self._stream, "isatty", lambda: False)())
        self._min_interval_s = min_interval_s
        self._last_draw = 0.0
        self._last_tenth = -1
        self._t0 = time.monotonic()

    def __enter__(self) -> "Progress":
        return self

    def __exit__(self, *exc) -> None:
        self.close()

    def update(self, n: int = 1) -> None:
        self.done += n
        now = time.monotonic()
        if self._tty:
            if now - self._last_draw >= self._min_interval_s or self.done >= self.total:
                self._last_draw = now
                self._stream.write("\r" + self._line(now))
                self._stream.flush()
        elif self.total:
            tenth = 10 * self.done // self.total
            if tenth != self._last_tenth:
                self._last_tenth = tenth
                self._stream.write(self._line(now) + "\n")
                self._stream.flush()

    def close(self) -> None:
        if self._tty:
            self._stream.write("\r" + self._line(time.monotonic()) + "\n")
            self._stream.flush()

    def _line(self, now: float) -> str:
        frac = self.done / self.total if self.total else 1.0
        width = 30
        filled = int(round(width * min(frac, 1.0)))
        rate = self.done / max(now - self._t0, 1e-9)
        return (f"{self.label} [{'#' * filled}{'.' * (width - filled)}] "
                f"{self.done}/{self.total} {100 * frac:5.1f}% {rate:6.1f}/s")
