"""Waiting in tests on a condition, never on a fixed time: poll a predicate until it holds or a
deadline passes."""
from __future__ import annotations

from collections.abc import Callable
import time


def wait_for(predicate: Callable[[], object], timeout_s: float, interval_s: float = 0.02) -> bool:
    """True as soon as ``predicate()`` is true, polled every ``interval_s``; after ``timeout_s``
    its last value (so a caller asserts on the result and a hang fails instead of blocking)."""
    deadline = time.monotonic() + timeout_s
    while time.monotonic() < deadline:
        if predicate():
            return True
        time.sleep(interval_s)  # the polling period
    return bool(predicate())
