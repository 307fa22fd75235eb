"""Waiting on another process in a test: poll a condition until it holds or the time is up."""

from __future__ import annotations

import time
from collections.abc import Callable


def wait_until(condition: Callable[[], object], timeout_s: float, poll_s: float = 0.05) -> bool:
    """Whether ``condition()`` became true within ``timeout_s`` (checked every ``poll_s``, and once more at the end)."""
    deadline = time.monotonic() + timeout_s
    while not condition():
        if time.monotonic() >= deadline:
            return bool(condition())
        time.sleep(poll_s)
    return True
