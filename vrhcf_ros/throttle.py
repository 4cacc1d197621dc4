"""Rate-limited log messages: one budget per key, with a count of what was suppressed."""
from __future__ import annotations

from collections import Counter
import threading
import time
from typing import Any


class Throttle:
    """Log at most one message per ``period_s`` and key; the next one says how many were held."""

    def __init__(self, logger: Any, period_s: float) -> None:
        self._logger = logger
        self.period_s = period_s
        self._last: dict[str, float] = {}
        self._suppressed: Counter = Counter()
        self._lock = threading.Lock()

    def warn(self, key: str, text: str, *, error: bool = False) -> None:
        now = time.monotonic()
        with self._lock:
            last = self._last.get(key)
            if last is not None and now - last < self.period_s:
                self._suppressed[key] += 1
                return
            self._last[key] = now
            suppressed = self._suppressed.pop(key, 0)
        if suppressed:
            text += f' ({suppressed} more like this since the last warning)'
        # Two call sites: rclpy's logger refuses a second severity from one line.
        if error:
            self._logger.error(text)
        else:
            self._logger.warning(text)
