"""Rate-limited error lines for the nodes: a flood of bad messages costs a few log lines, not one per message.

    errors = RateLimitedLog(node.get_logger().error)
    errors("feature", f"bad feature message ... dropped: {e}")

Per key a token bucket: up to `burst` lines at once, then one line per `period_s`; calls in between are
counted, and the next line written says how many were suppressed. `total[key]` counts every call. A flood of
5,000 bad messages in 10 s costs at most burst + 10 lines.
"""
from __future__ import annotations

import time
from collections import Counter
from typing import Callable


class RateLimitedLog:
    def __init__(self, write: Callable[[str], object], burst: int = 10, period_s: float = 1.0,
                 clock: Callable[[], float] = time.monotonic):
        self.write, self.burst, self.period_s, self.clock = write, int(burst), float(period_s), clock
        self.total: Counter[str] = Counter()
        self._suppressed: Counter[str] = Counter()
        self._tokens: dict[str, tuple[float, float]] = {}   # key -> (tokens, at time)

    def __call__(self, key: str, text: str) -> bool:
        """Count one event of `key`; write `text` if the key's bucket has a token. True if written."""
        self.total[key] += 1
        now = self.clock()
        tokens, at = self._tokens.get(key, (float(self.burst), now))
        tokens = min(float(self.burst), tokens + (now - at) / self.period_s)
        if tokens < 1.0:
            self._tokens[key] = (tokens, now)
            self._suppressed[key] += 1
            return False
        self._tokens[key] = (tokens - 1.0, now)
        n = self._suppressed.pop(key, 0)
        self.write(text + (f" [{n} more like this suppressed; {self.total[key]} in all]" if n else ""))
        return True
